"""Deterministic under a seed on the CPU: the products of a seeded call are the same in a fresh
process, whatever Python's hash seed, and on a fresh numba cache as on a warm one."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

SRC = str(Path(__file__).resolve().parents[1] / "src")


def _fresh(script: str, *, hash_seed: int, cache: Path) -> str:
    """``script``'s stdout in a fresh interpreter of this gatetrace, with ``PYTHONHASHSEED``
    and numba's cache folder given."""
    path = os.environ.get("PYTHONPATH")
    env = {
        **os.environ,
        "PYTHONHASHSEED": str(hash_seed),
        "NUMBA_CACHE_DIR": str(cache),
        "PYTHONPATH": SRC if not path else os.pathsep.join((SRC, path)),
    }
    out = subprocess.run(
        [sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, out.stderr
    return out.stdout


_SOLVE = """
import hashlib
import numpy as np
from gatetrace.wind.solver import SolverConfig, build_lattice, solve_direction
cfg = SolverConfig(resolution=8.0, margin=24.0, sponge=24.0, min_top=96.0, store_height=64.0,
                   u_top=0.05, surround="open")
hm = np.zeros((80, 80))
hm[30:50, 30:50] = 40.0
hm[10:20, 55:70] = 25.0
r = solve_direction(build_lattice(hm, 2.0, cfg), 30.0, max_steps=20)
print(hashlib.sha256(r.mean.tobytes() + r.rms.tobytes()).hexdigest())
"""


def test_a_wind_solve_on_a_fresh_numba_cache_is_that_of_a_warm_one(tmp_path: Path) -> None:
    # numba ran the step kernel it had just compiled from another build of its loop than the
    # one it cached: the first wind build of an install solved other fields (float32's last
    # place from the second step on) than every later one
    cache = tmp_path / "numba"
    first = _fresh(_SOLVE, hash_seed=1, cache=cache)  # (compiles: a fresh cache)
    assert any(cache.rglob("*.nbi"))
    assert _fresh(_SOLVE, hash_seed=2, cache=cache) == first  # (loads the cached kernels)
