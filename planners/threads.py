"""One BLAS thread while a plan is computed, so that its result does not depend on the core count.

The direct method's local optimum is round-off sensitive: on thesis-8.1 the optimised-heading
plan ended at 19.14 s with one BLAS thread and at 22.94 s with two, from the same start, on the
same machine. Two libraries set that round-off: the OpenBLAS of numpy/scipy (the re-check, the
least-squares fits), which :mod:`threadpoolctl` limits, and the OpenBLAS that CasADi bundles
for IPOPT's linear solver (``libcasadi-tp-openblas``), which threadpoolctl does not know; its
own ``openblas_set_num_threads`` limits it. :func:`planners.planner.plan` holds both at one
thread over the whole direct method, waypoint selection included, and the plan is then
bit-identical to one run under ``OMP_NUM_THREADS=1`` on any core count (thesis-8.1 fixed/direct
on two cores: 11.776488062638482 s, 274 IPOPT iterations either way; 11.70 s in 187 iterations
with two threads). An iteration is no slower (0.043 s against 0.051 s there): the problems are
small and dense.

Results can still differ between CPU types (OpenBLAS picks its kernels by architecture).
"""

from __future__ import annotations

import ctypes
import importlib.util
from contextlib import contextmanager
from functools import cache
from pathlib import Path

__all__ = ["single_thread_blas"]

# the name its dependants ask the loader for (its SONAME) first, so that they share this copy
_CASADI_OPENBLAS = ("libcasadi-tp-openblas.so.0", "libcasadi-tp-openblas.so",
                    "libcasadi-tp-openblas.dylib", "libcasadi-tp-openblas.dll")


@cache
def _casadi_openblas():
    """CasADi's bundled OpenBLAS (a ctypes handle), or None where CasADi or it is absent."""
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
    """Run the body with one thread in numpy/scipy's BLAS and in CasADi's; restore on exit."""
    from threadpoolctl import threadpool_limits

    lib = _casadi_openblas()
    if lib is not None:
        before = lib.openblas_get_num_threads()
        lib.openblas_set_num_threads(1)
    try:
        with threadpool_limits(limits=1, user_api="blas"):
            yield
    finally:
        if lib is not None:
            lib.openblas_set_num_threads(before)
