"""How a virtual path moves with its waypoint parameters: exact ``d P^(r)(t) / d tau_j``.

The waypoint-parameter path stage (:func:`planners.stages.optimise_waypoint_path`) moves the interior
``tau_j`` with the grid ``t`` held; its constraint Jacobian needs the path's derivatives there
differentiated in them. Both kinds of :func:`planners.virtual.solve_path` are linear solves whose
matrices depend smoothly on ``tau``, so implicit differentiation gives the derivative exactly:

``"polynomial"``
    Only the waypoints' rows of ``M_a c_a = rhs_a`` (eq. 5.3) move:
    ``d c_a / d tau_j = -P_a'(tau_j) M_a^{-1} e_j``.
``"piecewise"``
    The same degree-7, C^6 spline (breakpoints at the waypoints and the thirds of each segment;
    the waypoints interpolated, the end conditions met, the snap energy plus the solver's tiny
    velocity term minimised), written per piece in that piece's own coordinate ``u in [0, 1]``.
    There every entry of the KKT system is a constant times a power of the piece's length, so
    its derivative is written down entry by entry; the grid point's place in its piece adds
    the chain rule through ``u``. The velocity term's weight does not depend on ``tau``
    (:func:`planners.virtual.velocity_weight`).
"""

from __future__ import annotations

from collections.abc import Callable
from functools import lru_cache

import numpy as np
from scipy.interpolate import make_interp_spline
from scipy.sparse import coo_matrix
from scipy.sparse.linalg import splu

from planners.heading import hold_index, motion_directions, velocity_samples
from planners.virtual import (
    BASES,
    KNOTS_PER_SEGMENT,
    MAX_ORDER,
    SPLINE_DEGREE,
    VirtualPath,
    basis_coordinate,
    condition_rows,
    derivative_coefs,
    gauss_gram,
    polynomial_system,
    velocity_weight,
)

__all__ = ["cost_gradient", "tau_derivatives", "velocity_heading_derivatives"]

_DEG = SPLINE_DEGREE
_PIECES = KNOTS_PER_SEGMENT + 1  # pieces per segment between two waypoints


def tau_derivatives(path: VirtualPath, t: np.ndarray, max_order: int = MAX_ORDER) -> np.ndarray:
    """``(W - 2, max_order + 1, N, 3)``: ``d P^(r)(t_n) / d tau_j`` for the interior ``tau_j``.

    ``t`` is held fixed (the feasibility grid). For the piecewise kind ``max_order`` is at most
    7, the degree; orders 6 and 7 jump at the breaks (a break reads the piece after it).
    """
    t = np.asarray(t, dtype=float)
    if path.kind == "polynomial":
        return _polynomial(path, t, max_order)
    if max_order > _DEG:
        raise ValueError(f"max_order must be at most {_DEG} for the piecewise kind "
                         f"(got {max_order})")
    return _piecewise(path, t, max_order)


def velocity_heading_derivatives(path: VirtualPath, t: np.ndarray,
                                 d_derivatives: Callable[[np.ndarray, int], np.ndarray]
                                 | None = None, samples: int = 2001) -> np.ndarray:
    """``(C, 3, N)``: the moves of the velocity heading (orders 0-2 on ``t``) with the path's.

    :func:`planners.heading.velocity_heading`, under ``C`` moves of the path.
    ``d_derivatives(s, r)`` gives the moves of ``P, ..., P^(r)`` on ``s`` ``(C, r + 1, S, 3)``
    (default: the interior waypoint parameters', :func:`tau_derivatives`). The heading
    interpolates the planar direction angles on ``samples`` points (linear in those angles),
    each ``atan2(u_y, u_x)`` moving by ``cross(u, du) / |u|^2`` with ``u`` the direction vector
    of :func:`planners.heading.velocity_samples` (the velocity, or its Taylor series near a
    rest end) and ``du`` its move; a held sample moves as the one it holds.
    """
    tau = np.linspace(0.0, 1.0, samples)
    u, moving = velocity_samples(path, tau)
    if d_derivatives is None:
        def d_derivatives(s, r):
            return tau_derivatives(path, s, max_order=r)
    du = motion_directions(path, tau, d_derivatives)  # (C, S, 3)
    if not moving.any():
        return np.zeros((du.shape[0], 3, len(t)))
    sp2 = np.where(moving, u[:, 0] ** 2 + u[:, 1] ** 2, 1.0)
    d_angle = (u[:, 0] * du[..., 1] - u[:, 1] * du[..., 0]) / sp2
    spline = make_interp_spline(tau, d_angle[:, hold_index(moving)].T, k=5)
    return np.stack([spline(t, nu).T for nu in range(3)], axis=1)


def cost_gradient(path: VirtualPath) -> np.ndarray:
    """``(W - 2,)``: ``d J / d tau_j`` of eq. 5.4's ``J = int_0^1 |P'|^2``, exact.

    ``2 int P' . dP'/dtau_j`` by Gauss-Legendre on each polynomial piece (8 nodes: the product
    has degree at most 13 in a piece, 2 (deg - 1) for the polynomial kind).
    """
    if path.kind == "piecewise":
        breaks = np.unique(path.splines[0].t)
        n_nodes = _DEG + 1
    else:
        breaks = np.array([0.0, 1.0])
        n_nodes = max(path.degrees) + 1
    nodes, weights = np.polynomial.legendre.leggauss(n_nodes)
    a, b = breaks[:-1, None], breaks[1:, None]
    t = (0.5 * (b - a) * nodes + 0.5 * (a + b)).ravel()
    w = (0.5 * (b - a) * weights).ravel()
    d = tau_derivatives(path, t, max_order=1)[:, 1]  # (W - 2, N, 3)
    return 2.0 * np.einsum("n,na,jna->j", w, path(t, 1), d)


def _polynomial(path: VirtualPath, t: np.ndarray, max_order: int) -> np.ndarray:
    tau, nt = path.tau, len(path.tau) - 2
    ops = BASES[path.basis]
    x = basis_coordinate(t, path.basis)
    slope = path(tau[1:-1], 1)  # (nt, 3): P'(tau_j)
    out = np.zeros((nt, max_order + 1) + t.shape + (3,))
    for a in range(3):
        m, _ = polynomial_system(path.waypoints, tau, path.start, path.end, path.basis, a)
        cols = np.linalg.solve(m, np.eye(len(m))[:, 1:len(tau) - 1])  # M^{-1} e_j
        for j in range(nt):
            ders = derivative_coefs(-slope[j, a] * cols[:, j], path.basis, max_order)
            for r in range(max_order + 1):
                out[j, r, ..., a] = ops.val(x, ders[r])
    return out


def _monomial_rows(u: np.ndarray, order: int) -> np.ndarray:
    """``(len(u), 8)``: ``d^order/du^order`` of ``1, u, ..., u^7``."""
    k = np.arange(_DEG + 1)
    fall = np.ones(_DEG + 1)
    for i in range(order):
        fall = fall * (k - i)
    power = np.maximum(k - order, 0)
    return fall * np.asarray(u, float)[:, None] ** power


def _piece_grams() -> tuple[np.ndarray, np.ndarray]:
    """``int_0^1 phi_k^(r) phi_l^(r) du`` for the monomials, ``r`` = 4 and 1 (exact)."""
    unit = np.array([0.0, 1.0])
    return tuple(gauss_gram(unit, _DEG + 1, lambda u, r=r: _monomial_rows(u, r)) for r in (4, 1))


class _Entries:
    """Sparse entries ``coef * length[piece] ** power``: the matrix and its derivative."""

    def __init__(self):
        self.rows, self.cols, self.coef, self.piece, self.power = [], [], [], [], []

    def add(self, rows, cols, coef, piece: int, power: int):
        rows, cols, coef = np.broadcast_arrays(np.asarray(rows), np.asarray(cols),
                                               np.asarray(coef, float))
        self.rows.append(rows.ravel())
        self.cols.append(cols.ravel())
        self.coef.append(coef.ravel())
        self.piece.append(np.full(rows.size, piece))
        self.power.append(np.full(rows.size, power))

    def freeze(self, size: int):
        for name in ("rows", "cols", "coef", "piece", "power"):
            setattr(self, name, np.concatenate(getattr(self, name)))
        self.size = size

    def matrix(self, length: np.ndarray):
        val = self.coef * length[self.piece] ** self.power
        return coo_matrix((val, (self.rows, self.cols)), shape=(self.size, self.size)).tocsc()

    def derivative_times(self, length: np.ndarray, d_length: np.ndarray, z: np.ndarray
                         ) -> np.ndarray:
        """``(dK/d theta) z`` for ``d_length = d length / d theta`` (``(P,)`` or ``(P, C)``)."""
        lp = length[self.piece]
        val = self.coef * self.power * lp ** (self.power - 1)
        dl = d_length[self.piece]
        contrib = (val * z[self.cols])[:, None] * (dl if dl.ndim == 2 else dl[:, None])
        out = np.zeros((len(z), contrib.shape[1]))
        np.add.at(out, self.rows, contrib)
        return out if d_length.ndim == 2 else out[:, 0]


@lru_cache(maxsize=32)
def _kkt(n_seg: int, scale: float, weight: float, pattern: tuple) -> tuple[_Entries, list]:
    """The piecewise solve's KKT system in the pieces' monomial coefficients, by entry.

    Variables ``8`` per piece, then one multiplier per row: the waypoints (each at its
    segment's first piece), C^6 at every break, the end conditions of ``pattern`` (``(tau,
    order)`` pairs, in :func:`planners.virtual.condition_rows`'s order). Objective
    ``scale^7 (E_snap + weight E_vel)``; derivative rows times ``scale^r`` (constants, for the
    conditioning). Returns the entries and, per end condition, its row and order (cached:
    none of it depends on ``tau``).
    """
    n_piece = _PIECES * n_seg
    nc = _DEG + 1
    g4, g1 = _piece_grams()
    at_0 = [_monomial_rows(np.zeros(1), r)[0] for r in range(_DEG)]
    at_1 = [_monomial_rows(np.ones(1), r)[0] for r in range(_DEG)]
    block = np.arange(nc)
    ent = _Entries()
    for m in range(n_piece):  # piece m's snap energy is l^-7 a^T g4 a, its velocity l^-1 a^T g1 a
        ix = m * nc + block
        ent.add(ix[:, None], ix[None, :], scale ** 7 * g4, m, -7)
        ent.add(ix[:, None], ix[None, :], scale ** 7 * weight * g1, m, -1)
    row = nc * n_piece

    def constraint(piece, coef, power):  # a row's entries, and their transpose
        ent.add(row, piece * nc + block, coef, piece, power)
        ent.add(piece * nc + block, row, coef, piece, power)

    for i in range(n_seg):
        constraint(_PIECES * i, at_0[0], 0)
        row += 1
    constraint(n_piece - 1, at_1[0], 0)
    row += 1
    for m in range(n_piece - 1):  # l_m^-r q_m^(r)(1) = l_{m+1}^-r q_{m+1}^(r)(0), r = 0..6
        for r in range(_DEG):
            constraint(m, scale ** r * at_1[r], -r)
            constraint(m + 1, -scale ** r * at_0[r], -r)
            row += 1
    rhs_rows = []
    for tt, order in pattern:
        piece, at = (0, at_0) if tt == 0.0 else (n_piece - 1, at_1)
        constraint(piece, scale ** order * at[order], -order)
        rhs_rows.append((row, order))
        row += 1
    ent.freeze(row)
    return ent, rhs_rows


def _piecewise(path: VirtualPath, t: np.ndarray, max_order: int) -> np.ndarray:
    tau = path.tau
    w_count = len(tau)
    n_seg = w_count - 1
    n_piece = _PIECES * n_seg
    seg = np.repeat(np.arange(n_seg), _PIECES)
    frac = np.tile(np.arange(_PIECES) / _PIECES, n_seg)
    h = np.diff(tau)
    length = h[seg] / _PIECES
    starts = tau[seg] + frac * h[seg]
    # d length / d tau_j and d start / d tau_j, columns for the interior j = 1 .. W - 2
    nt = w_count - 2
    d_len = np.zeros((n_piece, nt))
    d_start = np.zeros((n_piece, nt))
    for j in range(1, w_count - 1):
        left, right = seg == j - 1, seg == j  # h_{j-1} grows with tau_j, h_j shrinks
        d_len[left, j - 1] = 1.0 / _PIECES
        d_len[right, j - 1] = -1.0 / _PIECES
        d_start[left, j - 1] = frac[left]
        d_start[right, j - 1] = 1.0 - frac[right]
    scale = 1.0 / n_piece  # the mean length: rows scaled by scale**r (conditioning only)
    weight = velocity_weight(w_count)  # E_snap + weight E_vel, as the solver
    n_var = (_DEG + 1) * n_piece
    out = np.zeros((nt, max_order + 1) + t.shape + (3,))
    systems: dict = {}
    for a in range(3):
        extra = condition_rows(tau, path.start, path.end, a)
        pattern = tuple((tt, o) for tt, o, _ in extra)
        if pattern not in systems:
            ent, rhs_rows = _kkt(n_seg, scale, weight, pattern)
            systems[pattern] = (ent, splu(ent.matrix(length)), rhs_rows)
        ent, lu, rhs_rows = systems[pattern]
        rhs = np.zeros(ent.size)
        rhs[n_var:n_var + n_seg] = path.waypoints[:-1, a]
        rhs[n_var + n_seg] = path.waypoints[-1, a]
        for (r_index, order), (_, _, value) in zip(rhs_rows, extra, strict=True):
            rhs[r_index] = scale ** order * value
        z = lu.solve(rhs)
        dz = -lu.solve(ent.derivative_times(length, d_len, z))  # (size, nt)
        coef = z[:n_var].reshape(n_piece, _DEG + 1)
        d_coef = dz[:n_var].reshape(n_piece, _DEG + 1, nt)
        _evaluate(out[..., a], t, starts, length, d_start, d_len, coef, d_coef, max_order)
    return out


def _evaluate(out: np.ndarray, t: np.ndarray, starts: np.ndarray, length: np.ndarray,
              d_start: np.ndarray, d_len: np.ndarray, coef: np.ndarray, d_coef: np.ndarray,
              max_order: int) -> None:
    """Fill ``out`` ``(nt, orders) + t.shape`` with one axis's derivatives at the fixed ``t``.

    ``P^(r)(t) = l^-r q^(r)(u)`` with ``u = (t - start) / l``: the coefficients, ``l^-r`` and
    ``u`` all move with ``tau_j``.
    """
    flat = t.ravel()
    m = np.clip(np.searchsorted(starts, flat, side="right") - 1, 0, len(starts) - 1)
    ell = length[m]
    u = (flat - starts[m]) / ell
    du = -(d_start[m] + u[:, None] * d_len[m]) / ell[:, None]  # (N, nt)
    dl = d_len[m]  # (N, nt)
    a, da = coef[m], d_coef[m]  # (N, 8), (N, 8, nt)
    for r in range(max_order + 1):
        rows, nxt = _monomial_rows(u, r), _monomial_rows(u, r + 1)
        val = np.einsum("nk,nk->n", rows, a)
        term = (np.einsum("nk,nkj->nj", rows, da) - r * dl / ell[:, None] * val[:, None]
                + np.einsum("nk,nk->n", nxt, a)[:, None] * du)
        out[:, r] = (term * ell[:, None] ** -r).T.reshape((-1,) + t.shape)
