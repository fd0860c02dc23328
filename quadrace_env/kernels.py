"""One threading policy for the compiled batch kernels: serial below a batch size, threaded above.

Every numba kernel that loops over batch members exists in two variants with one per-member
body (an ``inline="always"`` function): a serial loop and a ``prange`` loop compiled with
``parallel=True``. They do the same arithmetic per member, so they return the same numbers
(``tests/unit/quadrace_env/test_kernels.py``). A threaded call hands its members to numba's
thread pool and waits for every thread; for a small batch that wait is the whole cost (a thread
descheduled by another process stalls each call by milliseconds), so a batch smaller than
:data:`PARALLEL_THRESHOLD` members runs serially. The variants have their own names because
numba's on-disk cache is keyed by function name: one Python function compiled twice would share
a cache entry.

Usage, in the module that defines the variants::

    _STEP = BatchKernel("integrator.rk4_step", _rk4_serial, _rk4_parallel)
    out = _STEP.select(n)(...)

Every :class:`BatchKernel` is listed in :data:`KERNELS` (by name), which the tests walk.

How the threads wait is the other half of the policy (:func:`configure_threading`, run when
this module is imported). numba's default threading layer here is OpenMP (GNU libgomp), whose
idle threads spin by default: on a 2-core machine with another busy process, a spinning
thread holds the core the thread doing the work needs, and a threaded RK4 step of 512 members
took 15 ms instead of 0.1 ms (``benchmarks/bench_envs.py --load``). So, unless the user chose
(``OMP_WAIT_POLICY`` or ``NUMBA_THREADING_LAYER`` set), idle OpenMP threads sleep
(``OMP_WAIT_POLICY=PASSIVE``, which libgomp reads when it is loaded, and which child processes
inherit); where libgomp was already loaded before this module (``import torch`` first: torch
ships its own), it is too late for that, and numba's own ``workqueue`` layer (whose threads
sleep) is chosen instead.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numba

__all__ = ["PARALLEL_THRESHOLD", "BatchKernel", "KERNELS", "configure_threading"]

#: batches of at least this many members run the threaded variant (a 2-core machine under
#: load: the threaded RK4 step pays off from a few hundred members on)
PARALLEL_THRESHOLD = 512


def _libgomp_loaded() -> bool:
    """Whether a GNU OpenMP runtime is mapped into this process already (Linux; else False)."""
    try:
        with open("/proc/self/maps") as fh:
            return any("libgomp" in line for line in fh)
    except OSError:
        return False


def configure_threading() -> str:
    """Make numba's idle threads sleep instead of spin (see the module docstring).

    Returns what was done: ``"user"`` (``OMP_WAIT_POLICY`` or ``NUMBA_THREADING_LAYER`` was
    set, or the layer was chosen in ``numba.config``: left alone), ``"passive"``
    (``OMP_WAIT_POLICY=PASSIVE`` set for the OpenMP runtime numba will load) or
    ``"workqueue"`` (an OpenMP runtime was loaded already; numba's workqueue layer chosen).
    """
    if ("OMP_WAIT_POLICY" in os.environ or "NUMBA_THREADING_LAYER" in os.environ
            or numba.config.THREADING_LAYER != "default"):
        return "user"
    if _libgomp_loaded():
        numba.config.THREADING_LAYER = "workqueue"
        return "workqueue"
    os.environ["OMP_WAIT_POLICY"] = "PASSIVE"
    return "passive"


#: what :func:`configure_threading` did when the package was imported
THREADING = configure_threading()

#: every batch kernel of the package, by name (filled as the defining modules are imported)
KERNELS: dict[str, BatchKernel] = {}


@dataclass(frozen=True)
class BatchKernel:
    """The serial and threaded variants of one compiled kernel.

    Attributes:
        name: ``module.function`` of the public entry point that calls it.
        serial: the variant compiled without ``parallel``.
        parallel: the variant compiled with ``parallel=True`` (same per-member arithmetic).
    """

    name: str
    serial: Callable[..., Any]
    parallel: Callable[..., Any]

    def __post_init__(self) -> None:
        KERNELS[self.name] = self

    def select(self, n: int) -> Callable[..., Any]:
        """The variant for a batch of ``n`` members (threaded from :data:`PARALLEL_THRESHOLD`)."""
        return self.parallel if n >= PARALLEL_THRESHOLD else self.serial
