"""One threading policy for the compiled batch kernels: serial below a batch size, threaded above.

Every numba kernel that loops over batch members exists in two variants with one per-member
body (an ``inline="always"`` function): a serial loop and a ``prange`` loop compiled with
``parallel=True``. They do the same arithmetic per member, so they return the same numbers
(``tests/test_kernels.py``). A threaded call hands its members to numba's thread pool and waits
for every thread; for a small batch that wait is the whole cost (a thread descheduled by another
process stalls each call by milliseconds), so a batch smaller than :data:`PARALLEL_THRESHOLD`
members runs serially. The variants have their own names because numba's on-disk cache is keyed
by function name: one Python function compiled twice would share a cache entry.

Usage, in the module that defines the variants::

    _STEP = BatchKernel("integrator.rk4_step", _rk4_serial, _rk4_parallel)
    out = _STEP.select(n)(...)

Every :class:`BatchKernel` is listed in :data:`KERNELS` (by name), which the tests walk.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

__all__ = ["PARALLEL_THRESHOLD", "BatchKernel", "KERNELS"]

#: batches of at least this many members run the threaded variant (a 2-core machine under
#: load: the threaded RK4 step pays off from a few hundred members on)
PARALLEL_THRESHOLD = 512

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
