"""One place that sets how many CPU threads torch and numba use.

Both libraries run their parallel work on OpenMP, and here they load the same OpenMP runtime.
When numba starts its thread pool (lazily, at its first parallel kernel) it sets the runtime's
thread count to ``NUMBA_NUM_THREADS`` (all cores), which silently overrides an earlier
``torch.set_num_threads``. A training asked to use one thread then used two, and several
trainings on one machine starved each other (measured: two side-by-side runs fell from about
11,700 to 2,300 env-steps/s each). Starting numba's pool first and setting torch second keeps
both at the requested count.
"""

from __future__ import annotations

from typing import Any

from gatetrace.errors import GatetraceError

__all__ = ["launch_numba_pool", "refuse_forked_pool", "serial_twin", "set_compute_threads"]

#: The process that started numba's pool here (:func:`set_compute_threads`,
#: :func:`launch_numba_pool`); a forked child starts its own.
_launched_in: int | None = None


def set_compute_threads(threads: int) -> None:
    """Use ``threads`` threads for torch's intra-op work and as numba's default thread count
    (more than numba's pool holds: all of them); fewer than 1 is refused."""
    if not 1 <= int(threads) <= 1024:  # as `run --threads 0` is refused, not clamped to 1
        raise GatetraceError(f"threads must be in [1, 1024], got {threads}")
    threads = int(threads)
    global _launched_in
    import os

    import numba
    import torch

    # numba.set_num_threads launches numba's pool first (which resets OpenMP's count) ...
    numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
    _launched_in = os.getpid()
    # ... so torch's setting, made second, is the one that stays.
    torch.set_num_threads(threads)


def launch_numba_pool() -> None:
    """Start numba's thread pool now, keeping torch's thread count as it is: a caller that set
    ``torch.set_num_threads(1)`` and then stepped an env found torch on all cores after the
    env's first parallel kernel started the pool (and reset OpenMP's count). Every path to a
    ``parallel=True`` kernel calls it before its first one: the env when it is made, the field
    wind when it is made and ``lookup_field``, the wind solver's ``solve_direction``, the
    analysis's ``dtw_batch`` and the LSTM's compiled step loops. Once the pool runs, a check of
    one number."""
    global _launched_in
    import os

    if _launched_in == os.getpid():
        return
    import sys

    import numba

    torch = sys.modules.get("torch")  # (not imported: no count of its to keep, none to load)
    before = torch.get_num_threads() if torch is not None else None
    numba.set_num_threads(numba.get_num_threads())  # (launches the pool if it is not running)
    if torch is not None and torch.get_num_threads() != before:
        torch.set_num_threads(before)
    _launched_in = os.getpid()


def serial_twin(kernel: Any) -> Any:
    """The ``parallel=True`` numba ``kernel``'s Python code compiled without ``parallel`` (its
    ``prange`` a plain loop), under the name ``<name>_serial`` and cached as itself.

    For one drone: a parallel kernel in a process forked from one whose numba pool runs on GNU
    OpenMP (Gymnasium's ``AsyncVectorEnv`` forks on Linux) is killed ("fork() called from a
    process already using GNU OpenMP, this is unsafe"), and for one row the parallel launch
    only costs. Its own name keeps the two apart in numba's on-disk cache, which keys a
    function's entries by its name and code, not by its ``parallel`` flag."""
    import types

    import numba

    f = kernel.py_func
    name = f"{f.__name__}_serial"
    twin = types.FunctionType(f.__code__, f.__globals__, name, f.__defaults__, f.__closure__)
    twin.__qualname__ = f"{f.__qualname__}_serial"
    twin.__doc__ = f"{f.__name__} row after row (see gatetrace._threads.serial_twin)."
    return numba.njit(cache=True)(twin)


def refuse_forked_pool(what: str) -> None:
    """One :class:`GatetraceError` where ``what`` (parallel numba work) would run in a process
    forked from one whose numba pool runs on GNU OpenMP: the first parallel kernel there kills
    the process ("fork() called from a process already using GNU OpenMP, this is unsafe"),
    and its parent sees it end without a word. Nothing otherwise."""
    import os

    if _launched_in is None or _launched_in == os.getpid():
        return
    import numba

    try:
        layer = numba.threading_layer()
    except ValueError:  # (no pool launched after all)
        return
    if layer != "omp":
        return
    from numba.np.ufunc import omppool

    if getattr(omppool, "openmp_vendor", "GNU") != "GNU":
        return
    raise GatetraceError(
        f"{what} runs parallel numba kernels, which cannot run in a process forked from one "
        "whose numba thread pool runs on GNU OpenMP (the first one would kill it); start this "
        "worker process with the 'spawn' or 'forkserver' method (multiprocessing.get_context"
        "('spawn'), AsyncVectorEnv(..., context='spawn')), or give it single envs, which run "
        "serially"
    )
