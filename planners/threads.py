"""One BLAS thread while planning numerics run, so that a plan does not depend on the core count.

Two libraries set the round-off of a plan: the OpenBLAS of numpy/scipy (least-squares fits,
SLSQP's QP, the re-check), which :mod:`threadpoolctl` limits, and the OpenBLAS that CasADi bundles
for IPOPT's linear solver (``libcasadi-tp-openblas``), which threadpoolctl does not know; its own
``openblas_set_num_threads`` limits it. A multi-threaded BLAS sums in an order that depends on
the thread count, and a local optimiser that stops early lets that round-off pick its answer.

Every public planning entry point (:func:`planners.planner.plan` for every method, the
time-optimal solve, the heading QP, the WSA, the waypoint-parameter optimisation) is wrapped by
:func:`single_threaded`, so a plan is the same on one core or many. The CPU's kernel (what
``OPENBLAS_CORETYPE`` overrides) can still change the last bits; ``benchmarks/
bench_reproducibility.py`` measures how far that moves each plan.
"""

from __future__ import annotations

import ctypes
import functools
import importlib.util
import threading
from collections.abc import Callable
from contextlib import contextmanager
from functools import cache
from pathlib import Path
from typing import ParamSpec, TypeVar

__all__ = ["casadi_openblas", "single_thread_blas", "single_threaded"]

# the name its dependants ask the loader for (its SONAME) first, so that they share this copy
_CASADI_OPENBLAS = ("libcasadi-tp-openblas.so.0", "libcasadi-tp-openblas.so",
                    "libcasadi-tp-openblas.dylib", "libcasadi-tp-openblas.dll")

_lock = threading.Lock()
_depth = 0  # bodies inside single_thread_blas, over all threads
_restore = None  # undoes the outermost entry's limits

P = ParamSpec("P")
R = TypeVar("R")


@cache
def casadi_openblas():
    """CasADi's bundled OpenBLAS (a ctypes handle), or None where CasADi or it is absent.

    Threadpoolctl does not know this copy: :func:`single_thread_blas` sets its thread count here.
    """
    spec = importlib.util.find_spec("casadi")
    if spec is None or not spec.submodule_search_locations:
        return None
    folder = Path(next(iter(spec.submodule_search_locations)))
    for name in _CASADI_OPENBLAS:
        if (folder / name).is_file():
            try:
                lib = ctypes.CDLL(str(folder / name))
            except OSError:
                return None
            if hasattr(lib, "openblas_set_num_threads") and hasattr(
                    lib, "openblas_get_num_threads"):
                return lib
            return None
    return None


@contextmanager
def single_thread_blas():
    """Run the body with one thread in numpy/scipy's BLAS and in CasADi's; restore on exit.

    Re-entrant and cheap when nested. The thread counts are process-wide, so the count of
    bodies running is too (a lock guards it): the first to enter sets one thread, the last to
    leave restores the counts.
    """
    global _depth, _restore
    with _lock:
        if _depth == 0:
            from threadpoolctl import threadpool_limits

            lib = casadi_openblas()
            before = lib.openblas_get_num_threads() if lib is not None else None
            if lib is not None:
                lib.openblas_set_num_threads(1)
            limiter = threadpool_limits(limits=1, user_api="blas")

            def restore() -> None:
                limiter.restore_original_limits()
                if lib is not None:
                    lib.openblas_set_num_threads(before)

            _restore = restore
        _depth += 1
    try:
        yield
    finally:
        with _lock:
            _depth -= 1
            if _depth == 0 and _restore is not None:
                _restore()
                _restore = None


def single_threaded(fn: Callable[P, R]) -> Callable[P, R]:
    """Decorate a planning entry point to run under :func:`single_thread_blas`."""

    @functools.wraps(fn)
    def wrapper(*args: P.args, **kwargs: P.kwargs) -> R:
        with single_thread_blas():
            return fn(*args, **kwargs)

    wrapper.single_threaded = True  # type: ignore[attr-defined]
    return wrapper
