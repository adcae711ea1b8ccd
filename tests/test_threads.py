"""numba's thread pool is started before the first parallel kernel of every path, keeping the
caller's torch thread count (gatetrace._threads)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

#: One fresh interpreter (one pool per process) that forks a child per path: each child starts
#: from a process whose numba pool has not run, sets nothing, runs its path and exits with the
#: torch thread count it then finds (the parent set 1, and asked once, before any pool).
_PROBE = """
import os, sys, traceback
import numpy as np
import torch
torch.set_num_threads(1)
torch.get_num_threads()  # (asked before the pool starts, as a caller does)
import gatetrace._threads
from gatetrace.analysis.dtw import dtw_batch
from gatetrace.policy._lstm import masked_lstm
from gatetrace.wind.field import lookup_field
from gatetrace.wind.solver import SolverConfig, build_lattice, solve_direction


def dtw():
    dtw_batch([(np.arange(5.0), np.arange(6.0)), (np.arange(3.0), np.ones(4))])


def dtw_without_the_launch():  # (the probe sees the reset where nothing prevents it)
    gatetrace._threads._launched_in = os.getpid()
    dtw()


def solver():
    cfg = SolverConfig(resolution=8.0, margin=24.0, sponge=24.0, min_top=96.0,
                       store_height=64.0, u_top=0.05, surround="open")
    hm = np.zeros((80, 80))
    hm[30:50, 30:50] = 40.0
    solve_direction(build_lattice(hm, 2.0, cfg), 30.0, max_steps=2)


def field():
    lookup_field(np.zeros((2, 4, 4, 4, 3), np.float32), 10.0, 0.5, np.full((3, 3), 5.0))


def lstm():  # (resets within the sequence: the compiled step loops)
    lstm = torch.nn.LSTM(4, 8)
    starts = torch.zeros(3, 2)
    starts[1, 0] = 1.0
    with torch.no_grad():
        masked_lstm(lstm, torch.randn(3, 2, 4), (torch.zeros(1, 2, 8),) * 2, starts)


for run in (dtw, dtw_without_the_launch, solver, field, lstm):
    pid = os.fork()
    if pid == 0:
        try:
            run()
            code = torch.get_num_threads()
        except BaseException:
            traceback.print_exc()
            code = 100
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    print(run.__name__, os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1]), flush=True)
"""


@pytest.mark.skipif(not hasattr(os, "fork"), reason="the probe forks a child per path")
def test_every_parallel_path_keeps_the_callers_torch_thread_count() -> None:
    # the env started numba's pool when made; the DTW of the analysis, the wind solver, the
    # field lookup and the LSTM's compiled loops, the first parallel work of a process, reset
    # a caller's torch.set_num_threads(1) to numba's count (2 here)
    out = subprocess.run(
        [sys.executable, "-c", _PROBE], capture_output=True, text=True, timeout=300,
        env={**os.environ, "NUMBA_NUM_THREADS": "2"},
    )  # fmt: skip
    got = dict(line.split() for line in out.stdout.splitlines())
    assert got == {
        "dtw": "1", "dtw_without_the_launch": "2", "solver": "1", "field": "1", "lstm": "1"
    }, out.stdout + out.stderr  # fmt: skip
