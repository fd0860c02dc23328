"""Time mapping ``lambda(tau) = dt/dtau > 0`` (thesis 6.1) and the chain rule to the time domain.

A :class:`Mapping` is either

* ``"bspline"``: a clamped B-spline of degree 5 whose first and last ``5`` coefficients are
  repeated (the thesis repeats the boundary value 5 times), so ``lambda', lambda'', lambda'''``
  (and ``lambda''''``) vanish at both ends (eq. 6.8) and ``lambda(0)``, ``lambda(1)`` equal the
  boundary values exactly; the interior coefficients shape the curve without being interpolated.
* ``"polynomial"``: one polynomial through mapping values at uniformly spaced nodes with
  ``lambda' = lambda'' = lambda''' = 0`` at both ends (solved in a Chebyshev basis).

``t(tau) = int_0^tau lambda`` is exact (the antiderivative of either representation).

Chain rule (eqs. 6.3-6.7) written with ``u = 1/lambda`` (derivatives with respect to tau)::

    x'    = u P1
    x''   = u u' P1 + u^2 P2
    x'''  = u (u'^2 + u u'') P1 + 3 u^2 u' P2 + u^3 P3
    x'''' = u [(u'^3 + 4 u u' u'' + u^2 u''') P1 + (7 u u'^2 + 4 u^2 u'') P2 + 6 u^2 u' P3 + u^3 P4]

which expands to the thesis's expressions (tested against numerical differentiation).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import numpy.polynomial.chebyshev as cheb
from scipy.interpolate import BSpline

from planners.errors import PlannerError

__all__ = [
    "Mapping",
    "bspline_mapping",
    "polynomial_mapping",
    "boundary_mapping",
    "time_derivatives",
    "mapping_basis",
    "N_CLAMP",
]

DEGREE = 5
N_CLAMP = 5


@dataclass(frozen=True, eq=False)
class Mapping:
    """A mapping function ``lambda(tau)``.

    Attributes:
        kind: ``"bspline"`` or ``"polynomial"``.
        values: the optimisation vector: B-spline unique coefficients
            ``[lambda(0), c_1..c_m, lambda(1)]`` or polynomial node values.
        spline: ``lambda`` as a ``BSpline`` (for the polynomial kind, its exact B-spline form on
            one interval, so evaluation and integration share one code path).
    """

    kind: str
    values: np.ndarray
    spline: BSpline = field(repr=False)
    _antideriv: BSpline = field(repr=False)

    @property
    def start(self) -> float:
        """``lambda(0)``."""
        return float(self.spline(0.0))

    @property
    def end(self) -> float:
        """``lambda(1)``."""
        return float(self.spline(1.0))

    @property
    def duration(self) -> float:
        """``T = int_0^1 lambda dtau`` (eq. 6.2), seconds."""
        return float(self._antideriv(1.0))

    def derivatives(self, tau: np.ndarray, max_order: int = 3) -> np.ndarray:
        """``(max_order + 1,) + shape(tau)``: ``lambda, lambda', ...``."""
        t = np.asarray(tau, dtype=float)
        out = np.empty((max_order + 1,) + t.shape)
        out[0] = self.spline(t)
        for r in range(1, max_order + 1):
            out[r] = self.spline.derivative(r)(t) if r <= self.spline.k else 0.0
        return out

    def time(self, tau: np.ndarray) -> np.ndarray:
        """``t(tau)`` seconds."""
        return self._antideriv(np.asarray(tau, dtype=float))

    def tau_at(self, t: np.ndarray, *, iterations: int = 4) -> np.ndarray:
        """Inverse of :meth:`time` (monotone): table interpolation refined by Newton steps."""
        t = np.asarray(t, dtype=float)
        grid = np.linspace(0.0, 1.0, 2049)
        tau = np.interp(t, self.time(grid), grid)
        for _ in range(iterations):
            tau = np.clip(tau - (self.time(tau) - t) / self.spline(tau), 0.0, 1.0)
        return tau

    def minimum(self, samples: int = 2001) -> float:
        """Smallest ``lambda`` on a dense grid (must be > 0)."""
        return float(self.spline(np.linspace(0.0, 1.0, samples)).min())


def _finish(kind: str, values: np.ndarray, spline: BSpline) -> Mapping:
    values = np.array(values, dtype=float)
    values.setflags(write=False)
    return Mapping(kind, values, spline, spline.antiderivative())


def bspline_knots(n_values: int, *, grade: float = 1.0) -> np.ndarray:
    """Clamped knots for ``n_values`` unique values: uniform, or graded towards ``tau = 0``.

    There are ``n_values + 2 (N_CLAMP - 1)`` coefficients. The inner knots are ``u^grade`` for
    ``u`` uniform in ``(0, 1)``: ``grade = 1`` is the thesis's uniform spacing; ``grade > 1``
    crowds them towards the start, so ``lambda`` can change quickly there (the velocity heading
    from a rest start, where the first metres are slow, see :mod:`planners.planner`).
    """
    if not (np.isfinite(grade) and grade >= 1.0):
        raise ValueError(f"mapping knot grade must be a number >= 1 (1: uniform; got {grade!r})")
    n_coef = n_values + 2 * (N_CLAMP - 1)
    n_inner = n_coef - DEGREE - 1
    inner = np.linspace(0.0, 1.0, n_inner + 2)[1:-1] ** grade
    return np.concatenate([np.zeros(DEGREE + 1), inner, np.ones(DEGREE + 1)])


def bspline_mapping(values: np.ndarray, *, grade: float = 1.0) -> Mapping:
    """B-spline mapping from ``values = [lambda(0), interior..., lambda(1)]`` (>= 2 values).

    The first and last value are each repeated ``N_CLAMP`` times as coefficients; ``grade``
    spaces the knots (:func:`bspline_knots`).
    """
    v = np.asarray(values, dtype=float)
    if v.ndim != 1 or len(v) < 2 or not np.all(np.isfinite(v)):
        raise ValueError(f"mapping values must be a finite 1-D array of >= 2 values (got {v})")
    if v[0] <= 0 or v[-1] <= 0:
        raise ValueError(f"boundary mapping values must be > 0 (got {v[0]}, {v[-1]})")
    coefs = np.concatenate([np.full(N_CLAMP - 1, v[0]), v, np.full(N_CLAMP - 1, v[-1])])
    return _finish("bspline", v, BSpline(bspline_knots(len(v), grade=grade), coefs, DEGREE))


def polynomial_mapping(values: np.ndarray) -> Mapping:
    """Polynomial through ``values`` at uniform nodes.

    Its first three derivatives vanish at both ends (eq. 6.8).
    """
    v = np.asarray(values, dtype=float)
    if v.ndim != 1 or len(v) < 2 or not np.all(np.isfinite(v)):
        raise ValueError(f"mapping values must be a finite 1-D array of >= 2 values (got {v})")
    nodes = np.linspace(0.0, 1.0, len(v))
    n = len(v) + 6
    deg = n - 1
    x = 2.0 * nodes - 1.0
    m = np.zeros((n, deg + 1))
    m[: len(v)] = cheb.chebvander(x, deg)
    eye = np.eye(deg + 1)
    row = len(v)
    for end in (-1.0, 1.0):
        base = cheb.chebvander(np.array([end]), deg)[0]
        for order in (1, 2, 3):
            dmat = np.zeros((deg + 1, deg + 1))
            for j in range(order, deg + 1):
                dc = cheb.chebder(eye[j], order) * 2.0**order
                dmat[: len(dc), j] = dc
            m[row] = base @ dmat
            row += 1
    rhs = np.concatenate([v, np.zeros(6)])
    cond = np.linalg.cond(m)
    if cond > 1e13:
        raise PlannerError(
            f"polynomial mapping with {len(v)} values is ill-conditioned (cond {cond:.1e}); use "
            "fewer values or the B-spline mapping",
            status="ill_conditioned",
        )
    c = np.linalg.solve(m, rhs)
    # exact B-spline (Bernstein) form of the polynomial on [0, 1]: coefficients from samples
    knots = np.concatenate([np.zeros(deg + 1), np.ones(deg + 1)])
    grid = np.linspace(0.0, 1.0, deg + 1)
    design = BSpline.design_matrix(grid, knots, deg).toarray()
    coefs = np.linalg.solve(design, cheb.chebval(2.0 * grid - 1.0, c))
    return _finish("polynomial", v, BSpline(knots, coefs, deg))


def boundary_mapping(
    start: float, end: float, *, kind: Literal["bspline", "polynomial"] = "bspline",
    n_values: int = 2, grade: float = 1.0
) -> Mapping:
    """Mapping with only boundary values (stage 1): a smooth step from ``start`` to ``end``.

    ``n_values`` sets the size of the optimisation vector of the later stages; the interior
    values are sampled from the smooth step ``s(x) = x^4 (35 - 84x + 70x^2 - 20x^3)`` whose first
    three derivatives vanish at both ends.
    """
    x = np.linspace(0.0, 1.0, n_values)
    s = x**4 * (35 - 84 * x + 70 * x**2 - 20 * x**3)
    values = start + (end - start) * s
    return make_mapping(kind, values, grade=grade)


def make_mapping(kind: str, values: np.ndarray, *, grade: float = 1.0) -> Mapping:
    """Build a mapping of ``kind`` from its optimisation vector (``grade``: B-spline knots)."""
    if kind == "bspline":
        return bspline_mapping(values, grade=grade)
    if grade != 1.0:
        raise ValueError(f"mapping knot grade {grade!r} applies to the B-spline mapping only "
                         f"(kind {kind!r} has uniform nodes); use grade 1")
    if kind == "polynomial":
        return polynomial_mapping(values)
    raise ValueError(f"mapping kind must be 'bspline' or 'polynomial' (got {kind!r})")


def mapping_basis(kind: str, n_values: int, tau: np.ndarray, max_order: int = 3, *,
                  grade: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Both kinds are linear in their values: ``lambda^(r)(tau) = B[r] @ values``, ``T = w @ values``.

    Returns ``B`` (``(max_order + 1, N, n_values)``) and ``w`` (``(n_values,)``), so that a
    batch of value vectors is mapped by one matrix product (the planner's batched finite
    differences). The columns are the spline coefficients of ``1 + e_j`` minus those of ``1``
    (the builders reject non-positive boundary values, so unit vectors cannot be built).
    """
    ones = np.ones(n_values)
    base = make_mapping(kind, ones, grade=grade).spline
    cols = np.stack([make_mapping(kind, ones + e, grade=grade).spline.c - base.c
                     for e in np.eye(n_values)], axis=-1)
    spline = BSpline(base.t, cols, base.k)
    t = np.asarray(tau, dtype=float)
    out = np.empty((max_order + 1,) + t.shape + (n_values,))
    out[0] = spline(t)
    for r in range(1, max_order + 1):
        out[r] = spline.derivative(r)(t) if r <= spline.k else 0.0
    w = spline.antiderivative()(1.0)
    return out, np.asarray(w, dtype=float)


def time_derivatives(p: np.ndarray, lam: np.ndarray) -> np.ndarray:
    """Time-domain derivatives from virtual-domain ones (eqs. 6.3-6.7).

    Args:
        p: ``(R + 1, ...)`` with ``p[r] = d^r P / dtau^r`` for ``r = 0..R`` (``R <= 4``); any
            trailing shape (``(N, 3)`` positions, ``(N,)`` headings).
        lam: ``(4, N)`` ``lambda, lambda', lambda'', lambda'''`` at the same tau.

    Returns:
        ``(R + 1, ...)``: ``x, dx/dt, ..., d^R x/dt^R``.
    """
    p = np.asarray(p, dtype=float)
    lam = np.asarray(lam, dtype=float)
    extra = (None,) * (p.ndim - 1 - lam.ndim + 1)
    ders = chain_rule(list(p), [lam[i][(...,) + extra] for i in range(4)])
    return np.stack(np.broadcast_arrays(*ders))


def chain_rule(p: list, lam: list) -> list:
    """Eqs. 6.3-6.7 on any arithmetic type (numpy arrays, CasADi expressions).

    ``p[r]`` is ``d^r P / dtau^r`` for ``r = 0..R`` (``R <= 4``) and ``lam`` holds ``lambda``
    and its first three derivatives, broadcastable against them; returns the time derivatives
    ``x, dx/dt, ..., d^R x/dt^R``. The numpy feasibility and the CasADi path stage
    (:mod:`planners.path_nlp`) share it.
    """
    l0, l1, l2, l3 = lam
    u = 1.0 / l0
    u1 = -l1 * u**2
    u2 = -l2 * u**2 + 2.0 * l1**2 * u**3
    u3 = -l3 * u**2 + 6.0 * l1 * l2 * u**3 - 6.0 * l1**3 * u**4
    r = len(p) - 1
    out = [p[0]]
    if r >= 1:
        out.append(u * p[1])
    if r >= 2:
        out.append(u * u1 * p[1] + u**2 * p[2])
    if r >= 3:
        out.append(u * (u1**2 + u * u2) * p[1] + 3 * u**2 * u1 * p[2] + u**3 * p[3])
    if r >= 4:
        out.append(u * ((u1**3 + 4 * u * u1 * u2 + u**2 * u3) * p[1]
                        + (7 * u * u1**2 + 4 * u**2 * u2) * p[2]
                        + 6 * u**2 * u1 * p[3]
                        + u**3 * p[4]))
    return out
