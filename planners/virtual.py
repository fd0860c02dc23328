"""Virtual-domain trajectories (thesis 5.1): paths P(tau) in R^3 on tau in [0, 1].

Two kinds behind one interface, :class:`VirtualPath`:

``"polynomial"`` (the thesis, eqs. 5.2-5.3)
    One polynomial per axis through every waypoint at its parameter ``tau_i``, meeting the
    boundary derivative conditions given for that axis; the degree is the number of conditions
    minus one. The linear system ``M_a p_a = c_a`` is solved in a well-conditioned basis on
    ``[0, 1]`` (Chebyshev by default, Legendre or the thesis's monomials selectable: the
    polynomial is the same, only the conditioning differs). Its condition number is reported and
    a system worse than ``max_condition`` raises :class:`~planners.errors.PlannerError` instead
    of returning garbage (the thesis warns of this in 9.2).

``"piecewise"`` (the thesis's future-work suggestion)
    A degree-7 B-spline per axis with knots at every waypoint and two more inside each segment,
    hence C^6 (so C^4, as asked) at the joins, that interpolates the waypoints, meets the boundary
    conditions exactly and otherwise minimises the snap energy ``int (P'''')^2 dtau``: an
    equality-constrained QP solved exactly through its KKT system. Many waypoints stay well
    conditioned.

The waypoint parameters ``tau_i`` are optimised by :func:`planners.tau.optimise_tau` to minimise
``J = int_0^1 sum_a P_a'(tau)^2 dtau`` (eq. 5.4), evaluated exactly (polynomial algebra for the
polynomial kind, Gauss-Legendre rules that are exact for each polynomial piece otherwise).

Boundary conditions are ``(4, 3)`` arrays: rows are derivative orders 1..4 (velocity ... snap
with respect to tau), columns are axes; NaN means free.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from typing import Literal

import numpy as np
import numpy.polynomial.chebyshev as cheb
import numpy.polynomial.legendre as leg
import numpy.polynomial.polynomial as mono
from scipy.interpolate import BSpline
from scipy.linalg import null_space

from planners.errors import PlannerError
from planners.threads import single_threaded

__all__ = [
    "BASES",
    "KNOTS_PER_SEGMENT",
    "MAX_ORDER",
    "SPLINE_DEGREE",
    "BasisOps",
    "VirtualPath",
    "basis_coordinate",
    "condition_rows",
    "derivative_coefs",
    "free_conditions",
    "gauss_gram",
    "polynomial_system",
    "solve_path",
    "virtual_conditions",
]

MAX_ORDER = 4
Kind = Literal["polynomial", "piecewise"]
Basis = Literal["chebyshev", "legendre", "monomial"]


@dataclass(frozen=True)
class BasisOps:
    """numpy.polynomial routines of one basis, on x = 2 tau - 1 (tau itself for monomials)."""

    vander: object
    der: object
    mul: object
    integ: object
    val: object
    to_power: object
    scale: float  # d x / d tau
    lo: float  # x at tau = 0


#: each basis's :class:`BasisOps`, by name (the ``basis`` argument of :func:`solve_path`)
BASES = {
    "chebyshev": BasisOps(cheb.chebvander, cheb.chebder, cheb.chebmul, cheb.chebint, cheb.chebval,
                          cheb.cheb2poly, 2.0, -1.0),
    "legendre": BasisOps(leg.legvander, leg.legder, leg.legmul, leg.legint, leg.legval,
                         leg.leg2poly, 2.0, -1.0),
    "monomial": BasisOps(mono.polyvander, mono.polyder, mono.polymul, mono.polyint, mono.polyval,
                         np.asarray, 1.0, 0.0),
}
SPLINE_DEGREE = 7  # the piecewise kind's B-spline degree (C^6 at its knots)
KNOTS_PER_SEGMENT = 2  # the piecewise kind's knots inside each segment between waypoints


def free_conditions() -> np.ndarray:
    """A ``(4, 3)`` boundary-condition array with every derivative free."""
    return np.full((MAX_ORDER, 3), np.nan)


def _check_conditions(cond: np.ndarray | None, name: str) -> np.ndarray:
    if cond is None:
        return free_conditions()
    arr = np.array(cond, dtype=float)
    if arr.ndim == 2 and arr.shape[1] == 3 and arr.shape[0] <= MAX_ORDER:
        out = free_conditions()
        out[: arr.shape[0]] = arr
        return out
    raise ValueError(
        f"{name} must have shape (k, 3) with k <= {MAX_ORDER} (derivative orders 1..k by axis, "
        f"nan = free); got {arr.shape}"
    )


@dataclass(frozen=True, eq=False)
class VirtualPath:
    """A path in the virtual domain, ``tau in [0, 1]``.

    Attributes:
        kind: ``"polynomial"`` or ``"piecewise"``.
        tau: ``(W,)`` waypoint parameters (0 and 1 at the ends, strictly increasing).
        waypoints: ``(W, 3)`` waypoint positions, m.
        start: ``(4, 3)`` derivative conditions at tau = 0 (NaN free).
        end: ``(4, 3)`` derivative conditions at tau = 1.
        basis: polynomial basis used to solve (polynomial kind).
        condition_numbers: ``(3,)`` 2-norm condition number of each axis' system.
        cost: ``J`` of eq. 5.4 (exact).
        splines: the piecewise kind's one vector-valued B-spline (a 1-tuple; empty for the
            polynomial kind).
    """

    kind: str
    tau: np.ndarray
    waypoints: np.ndarray
    start: np.ndarray
    end: np.ndarray
    basis: str
    condition_numbers: np.ndarray
    cost: float
    _coefs: tuple = field(repr=False)
    splines: tuple = field(repr=False, default=())

    @property
    def degrees(self) -> tuple[int, ...]:
        """Polynomial degree per axis (polynomial kind) or the spline degree."""
        if self.kind == "piecewise":
            return (SPLINE_DEGREE,) * 3
        return tuple(len(c[0]) - 1 for c in self._coefs)

    @property
    def end_pieces(self) -> tuple[float, float]:
        """Lengths in tau of the first and the last polynomial piece."""
        if self.kind == "polynomial":
            return 1.0, 1.0
        pieces = KNOTS_PER_SEGMENT + 1
        return (float(self.tau[1] - self.tau[0]) / pieces,
                float(self.tau[-1] - self.tau[-2]) / pieces)

    def derivatives(self, tau: np.ndarray | float, max_order: int = MAX_ORDER) -> np.ndarray:
        """``(max_order + 1,) + shape(tau) + (3,)``: ``P, P', ..., P^(max_order)`` at ``tau``."""
        t = np.asarray(tau, dtype=float)
        out = np.empty((max_order + 1,) + t.shape + (3,))
        if self.kind == "piecewise":
            spl = self.splines[0]  # one vector-valued BSpline, coefficients (n, 3)
            for r in range(max_order + 1):
                out[r] = spl(t, nu=r) if r <= spl.k else 0.0
            return out
        ops = BASES[self.basis]
        x = basis_coordinate(t, self.basis)
        for a, ders in enumerate(self._coefs):
            if max_order >= len(ders):  # beyond the stored orders (a rest end's Taylor series)
                ders = derivative_coefs(ders[0], self.basis, max_order)
            for r in range(max_order + 1):
                out[r, ..., a] = ops.val(x, ders[r])
        return out

    def __call__(self, tau: np.ndarray | float, order: int = 0) -> np.ndarray:
        """``P^(order)(tau)``, shape ``shape(tau) + (3,)``."""
        return self.derivatives(tau, order)[order]

    def monomial_coefficients(self) -> list[np.ndarray]:
        """Per axis, the coefficients ``p_a,n`` of eq. 5.2 (ascending powers of tau)."""
        if self.kind != "polynomial":
            raise ValueError("monomial coefficients exist only for the polynomial kind")
        ops = BASES[self.basis]
        if self.basis == "monomial":
            return [np.array(ders[0]) for ders in self._coefs]
        return [_compose_affine(ops.to_power(ders[0])) for ders in self._coefs]

    def path_length(self, samples: int = 4001) -> float:
        """Arc length by dense trapezoidal quadrature of ``|P'|`` (m)."""
        tau = np.linspace(0.0, 1.0, samples)
        speed = np.linalg.norm(self(tau, 1), axis=-1)
        return float(np.trapezoid(speed, tau))


def _compose_affine(px: np.ndarray) -> np.ndarray:
    """Coefficients in tau of ``p(2 tau - 1)`` given ascending coefficients of ``p(x)``."""
    out = np.zeros(1)
    base = np.array([-1.0, 2.0])
    power = np.array([1.0])
    for coef in px:
        out = mono.polyadd(out, coef * power)
        power = mono.polymul(power, base)
    return out


def basis_coordinate(tau: np.ndarray, basis: str) -> np.ndarray:
    """``tau`` in ``basis``'s own coordinate (``x = 2 tau - 1``, or ``tau`` for monomials).

    Where the basis's polynomials are evaluated; :mod:`planners.path_sensitivity` uses it too.
    """
    ops = BASES[basis]
    return ops.lo + ops.scale * tau


def derivative_coefs(c: np.ndarray, basis: str, max_order: int) -> tuple[np.ndarray, ...]:
    """Coefficients in ``basis`` of ``P, P', ..., P^(max_order)`` (in tau) from ``P``'s ``c``.

    Stored with a path so its derivatives are evaluated without differentiating again.
    """
    ops = BASES[basis]
    out = [np.asarray(c, dtype=float)]
    for _ in range(max_order):
        prev = out[-1]
        out.append(ops.der(prev) * ops.scale if len(prev) > 1 else np.zeros(1))
    return tuple(out)


def _polynomial_cost(coefs: tuple, basis: str) -> float:
    """Exact ``sum_a int_0^1 P_a'(tau)^2 dtau`` by polynomial algebra (eq. 5.4)."""
    ops = BASES[basis]
    total = 0.0
    for ders in coefs:
        sq = ops.integ(ops.mul(ders[1], ders[1]))
        # int_0^1 f dtau = (F(x(1)) - F(x(0))) / (dx/dtau)
        total += (ops.val(ops.lo + ops.scale, sq) - ops.val(ops.lo, sq)) / ops.scale
    return float(total)


def validate_path(tau: np.ndarray, waypoints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    tau = np.asarray(tau, dtype=float)
    wp = np.asarray(waypoints, dtype=float)
    if wp.ndim != 2 or wp.shape[1] != 3 or len(wp) < 2:
        raise ValueError(f"waypoints must have shape (W >= 2, 3) (got {wp.shape})")
    if not np.all(np.isfinite(wp)):
        raise ValueError("waypoints must be finite")
    if tau.shape != (len(wp),):
        raise ValueError(f"tau must have one value per waypoint ({len(wp)}), got shape {tau.shape}")
    if tau[0] != 0.0 or tau[-1] != 1.0 or np.any(np.diff(tau) <= 0) or not np.all(np.isfinite(tau)):
        raise ValueError(
            f"tau must start at 0, end at 1 and strictly increase (eq. 5.5); got {np.round(tau, 4)}"
        )
    return tau, wp


@single_threaded
def solve_path(
    waypoints: np.ndarray,
    tau: np.ndarray,
    start: np.ndarray | None = None,
    end: np.ndarray | None = None,
    *,
    kind: Kind = "polynomial",
    basis: Basis = "chebyshev",
    max_condition: float = 1e13,
    check_condition: bool = True,
) -> VirtualPath:
    """Solve the path through ``waypoints`` at parameters ``tau`` with boundary conditions.

    Args:
        waypoints: ``(W, 3)`` positions in order, first = start, last = finish.
        tau: ``(W,)`` parameters, ``0 = tau_0 < ... < tau_{W-1} = 1``.
        start: ``(k, 3)`` derivative conditions at tau = 0 (orders 1..k, NaN free), k <= 4.
        end: ``(k, 3)`` at tau = 1.
        kind: ``"polynomial"`` (thesis) or ``"piecewise"`` (C^4+ spline).
        basis: ``"chebyshev"``, ``"legendre"`` or ``"monomial"`` (polynomial kind).
        max_condition: largest acceptable condition number of the linear system.
        check_condition: compute the condition number (an SVD per axis); optimisers switch it
            off inside their loop and check the final solve.

    Raises:
        PlannerError: the system is singular or worse conditioned than ``max_condition``.
        ValueError: malformed input (named).
    """
    tau, wp = validate_path(tau, waypoints)
    start = _check_conditions(start, "start")
    end = _check_conditions(end, "end")
    if basis not in BASES:
        raise ValueError(f"basis must be one of {sorted(BASES)} (got {basis!r})")
    if kind == "polynomial":
        return _solve_polynomial(wp, tau, start, end, basis, max_condition, check_condition)
    if kind == "piecewise":
        return _solve_piecewise(wp, tau, start, end, max_condition, check_condition)
    raise ValueError(f"kind must be 'polynomial' or 'piecewise' (got {kind!r})")


def condition_rows(tau: np.ndarray, start: np.ndarray, end: np.ndarray, axis: int):
    """(tau, order, value) triples for one axis: positions, then boundary derivatives."""
    rows = []
    for r in range(MAX_ORDER):
        if np.isfinite(start[r, axis]):
            rows.append((0.0, r + 1, start[r, axis]))
    for r in range(MAX_ORDER):
        if np.isfinite(end[r, axis]):
            rows.append((1.0, r + 1, end[r, axis]))
    return rows


@lru_cache(maxsize=512)
def _boundary_row(basis: str, deg: int, order: int, t: float) -> np.ndarray:
    """``d^order/dtau^order`` of every basis function of degree <= ``deg`` at ``t`` (cached)."""
    ops = BASES[basis]
    eye = np.eye(deg + 1)
    row = ops.vander(basis_coordinate(np.array([t]), basis), deg)[0]
    dmat = np.zeros((deg + 1, deg + 1))
    for j in range(order, deg + 1):
        dc = ops.der(eye[j], order) * ops.scale**order
        dmat[: len(dc), j] = dc
    out = row @ dmat
    out.setflags(write=False)
    return out


def polynomial_system(wp, tau, start, end, basis, axis: int) -> tuple[np.ndarray, np.ndarray]:
    """``M_a`` and ``c_a`` of eq. 5.3 for one axis: the waypoints' rows first, then the ends'."""
    extra = condition_rows(tau, start, end, axis)
    n = len(tau) + len(extra)
    deg = n - 1
    m = np.empty((n, deg + 1))
    m[: len(tau)] = BASES[basis].vander(basis_coordinate(tau, basis), deg)
    rhs = np.empty(n)
    rhs[: len(tau)] = wp[:, axis]
    for k, (t, order, value) in enumerate(extra):
        m[len(tau) + k] = _boundary_row(basis, deg, order, t)
        rhs[len(tau) + k] = value
    return m, rhs


def _solve_polynomial(wp, tau, start, end, basis, max_condition, check) -> VirtualPath:
    coefs, conds = [], []
    for a in range(3):
        m, rhs = polynomial_system(wp, tau, start, end, basis, a)
        n = len(rhs)
        cond = float(np.linalg.cond(m)) if check else float("nan")
        if check and (not np.isfinite(cond) or cond > max_condition):
            raise PlannerError(
                f"axis {a + 1}: the {n}x{n} polynomial system is ill-conditioned (condition number "
                f"{cond:.2e} > {max_condition:.0e}); use kind='piecewise', fewer waypoints or "
                "fewer boundary conditions",
                status="ill_conditioned",
            )
        try:
            c = np.linalg.solve(m, rhs)
        except np.linalg.LinAlgError as exc:
            raise PlannerError(f"axis {a + 1}: singular polynomial system ({exc})",
                               status="ill_conditioned") from exc
        coefs.append(derivative_coefs(c, basis, MAX_ORDER))
        conds.append(cond)
    cost = _polynomial_cost(tuple(coefs), basis)
    return VirtualPath(
        kind="polynomial", tau=tau, waypoints=wp, start=start, end=end, basis=basis,
        condition_numbers=np.array(conds), cost=cost, _coefs=tuple(coefs),
    )


def _spline_knots(tau: np.ndarray) -> np.ndarray:
    inner = []
    for a, b in zip(tau[:-1], tau[1:], strict=True):
        inner.extend(a + (b - a) * np.arange(1, KNOTS_PER_SEGMENT + 1) / (KNOTS_PER_SEGMENT + 1))
        inner.append(b)
    inner = np.array(inner[:-1])
    k = SPLINE_DEGREE
    return np.concatenate([np.zeros(k + 1), inner, np.ones(k + 1)])


def gram_matrices(knots: np.ndarray, orders: tuple[int, ...]) -> list[np.ndarray]:
    """Exact ``int_0^1 B_i^(r) B_j^(r)`` for each ``r`` in ``orders`` (cached per knot vector).

    Gauss-Legendre with ``k + 1`` nodes per knot interval is exact for the degree-2k products.
    The planner re-solves the path for the same waypoint parameters many times (once per
    boundary-value or finite-difference column), so the matrices are kept for recent knots.
    """
    return _grams_cached(knots.tobytes(), orders)


@lru_cache(maxsize=64)
def _grams_cached(key: bytes, orders: tuple[int, ...]) -> list[np.ndarray]:
    knots = np.frombuffer(key)
    k = SPLINE_DEGREE
    basis = BSpline(knots, np.eye(len(knots) - k - 1), k)
    return [gauss_gram(knots, k + 1, lambda x, r=r: basis(x, nu=r)) for r in orders]


def gauss_gram(knots: np.ndarray, nodes: int, values) -> np.ndarray:
    """``int f_i f_j`` over ``[knots[0], knots[-1]]`` of the columns of ``values(x)``.

    Gauss-Legendre with ``nodes`` nodes on each knot interval: exact where the products are
    polynomials of degree ``2 nodes - 1`` or less there (B-spline or monomial derivatives).
    ``values`` maps ``(S,)`` points to ``(S, n)`` function values.
    """
    x_gl, w_gl = np.polynomial.legendre.leggauss(nodes)
    breaks = np.unique(knots)
    a, b = breaks[:-1, None], breaks[1:, None]
    x = (0.5 * (b - a) * x_gl + 0.5 * (a + b)).ravel()
    w = (0.5 * (b - a) * w_gl).ravel()
    d = values(x)
    return d.T @ (w[:, None] * d)


@lru_cache(maxsize=64)
def velocity_weight(n_waypoints: int) -> float:
    """The velocity-energy term's weight against the snap energy in the piecewise solve.

    ``1e-9`` of the ratio of the two Gram matrices' largest entries on evenly spaced waypoint
    parameters: relative to the snap term whatever the scale of ``tau``, and the same for every
    ``tau`` of one waypoint count, so the path is a smooth function of ``tau``
    (:mod:`planners.path_sensitivity` differentiates it) where a weight taken from the actual
    Gram matrices would follow their largest entry from one piece to another.
    """
    h_snap, h_vel = gram_matrices(_spline_knots(np.linspace(0.0, 1.0, n_waypoints)), (MAX_ORDER, 1))
    return 1e-9 * float(np.abs(h_snap).max() / np.abs(h_vel).max())


def _solve_piecewise(wp, tau, start, end, max_condition, check) -> VirtualPath:
    k = SPLINE_DEGREE
    knots = _spline_knots(tau)
    n_basis = len(knots) - k - 1
    eye = np.eye(n_basis)
    basis = BSpline(knots, eye, k)
    h_snap, h_vel = gram_matrices(knots, (MAX_ORDER, 1))
    # a tiny velocity-energy term keeps the reduced Hessian definite where snap alone is flat
    h = (h_snap + velocity_weight(len(tau)) * h_vel) / np.abs(h_snap).max()
    pos_rows = basis(tau)
    boundary_rows = {(t, o): basis(np.array([t]), nu=o)[0]
                     for t in (0.0, 1.0) for o in range(1, MAX_ORDER + 1)}
    coefs, conds, cost = [], [], 0.0
    systems: dict = {}  # axes with the same condition rows share the matrix and null space
    for a in range(3):
        extra = condition_rows(tau, start, end, a)
        pattern = tuple((t, o) for t, o, _ in extra)
        rhs = np.concatenate([wp[:, a], [v for _, _, v in extra]])
        if pattern not in systems:
            amat = np.vstack([pos_rows] + [boundary_rows[key][None] for key in pattern])
            # Null-space method (well conditioned, unlike the raw KKT matrix): c = c_p + N z
            # with A c_p = b and A N = 0, then minimise the snap energy over z.
            row_scale = np.linalg.norm(amat, axis=1, keepdims=True)
            a_s = amat / row_scale
            cond = float(np.linalg.cond(a_s)) if check else float("nan")
            null = reduced = None  # None: dependent or contradictory conditions
            if not (len(a_s) > n_basis or (check and (not np.isfinite(cond)
                                                      or cond > max_condition))):
                null = null_space(a_s)
                reduced = (null.T @ h @ null, -null.T @ h)
            systems[pattern] = (a_s, row_scale, cond, null, reduced)
        a_s, row_scale, cond, null, reduced = systems[pattern]
        if null is None:
            raise PlannerError(
                f"axis {a + 1}: the piecewise conditions are dependent or contradictory "
                f"(condition number {cond:.2e}); check for coincident waypoints",
                status="ill_conditioned",
            )
        b_s = rhs / row_scale[:, 0]
        c_p = np.linalg.lstsq(a_s, b_s, rcond=None)[0]
        if null.shape[1]:
            z = np.linalg.solve(reduced[0], reduced[1] @ c_p)
            c = c_p + null @ z
        else:
            c = c_p
        coefs.append(c)
        conds.append(cond)
        cost += float(c @ h_vel @ c)
    return VirtualPath(
        kind="piecewise", tau=tau, waypoints=wp, start=start, end=end, basis="bspline",
        condition_numbers=np.array(conds), cost=cost, _coefs=(),
        splines=(BSpline(knots, np.stack(coefs, axis=-1), k),),
    )


def virtual_conditions(
    conditions: np.ndarray, lam: float = 1.0
) -> np.ndarray:
    """Virtual-domain boundary derivatives from time-domain ones (eqs. 6.8-6.9).

    With ``dt/dtau = lam`` at a boundary where the mapping's own derivatives vanish,
    ``P^(r)(tau) = x^(r)(t) lam^r``. ``conditions`` is ``(4, 3)`` (orders 1..4, NaN free).
    """
    cond = _check_conditions(conditions, "conditions")
    if not (np.isfinite(lam) and lam > 0):
        raise ValueError(f"lam must be a finite mapping value > 0 (got {lam})")
    powers = lam ** np.arange(1, MAX_ORDER + 1)
    return cond * powers[:, None]
