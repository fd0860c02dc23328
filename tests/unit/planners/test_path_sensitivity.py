"""The path solve's exact waypoint-parameter derivatives against central differences."""

import numpy as np
import pytest

from planners.heading import velocity_heading
from planners.path_sensitivity import cost_gradient, tau_derivatives, velocity_heading_derivatives
from planners.virtual import solve_path
from tests.unit.planners.test_virtual import END, START, WP
from tests.unit.planners.test_virtual import TAU_THESIS as TAU

GRID = np.linspace(0.0, 1.0, 97)  # breaks of the piecewise kind fall between and on samples


def _differences(kind, fun, h=1e-4, start=START, end=END):
    """Fourth-order central differences of ``fun(path)`` in each interior ``tau_j``."""
    out = []
    for j in range(1, len(TAU) - 1):
        f = {}
        for k in (-2, -1, 1, 2):
            tau = TAU.copy()
            tau[j] += k * h
            f[k] = fun(solve_path(WP, tau, start, end, kind=kind))
        out.append((8 * (f[1] - f[-1]) - (f[2] - f[-2])) / (12 * h))
    return np.stack(out)


@pytest.mark.parametrize("kind", ["polynomial", "piecewise"])
def test_tau_derivatives_match_central_differences(kind):
    path = solve_path(WP, TAU, START, END, kind=kind)
    exact = tau_derivatives(path, GRID)
    # a velocity-term weight that followed tau (planners.virtual.velocity_weight) failed here
    assert exact.shape == (len(TAU) - 2, 5, len(GRID), 3)
    fd = _differences(kind, lambda p: p.derivatives(GRID, 4))
    for r in range(5):  # each order relative to its own size along the path
        scale = np.abs(fd[:, r]).max()
        np.testing.assert_allclose(exact[:, r], fd[:, r], rtol=0, atol=1e-5 * scale)


@pytest.mark.parametrize("kind", ["polynomial", "piecewise"])
def test_waypoints_are_held_where_their_parameter_moves(kind):
    """P(tau_j) = wp_j for every tau: d/dtau_j [P(tau_j)] = dP/dtau_j (tau_j) + P'(tau_j) = 0."""
    path = solve_path(WP, TAU, START, END, kind=kind)
    for j in range(1, len(TAU) - 1):
        d = tau_derivatives(path, TAU[j:j + 1], max_order=1)[j - 1]
        np.testing.assert_allclose(d[0, 0] + path(TAU[j:j + 1], 1)[0], 0.0, atol=1e-6)


@pytest.mark.parametrize("kind", ["polynomial", "piecewise"])
def test_cost_gradient_matches_central_differences(kind):
    path = solve_path(WP, TAU, START, END, kind=kind)
    fd = _differences(kind, lambda p: np.array(p.cost))
    np.testing.assert_allclose(cost_gradient(path), fd, rtol=1e-5, atol=1e-6 * abs(fd).max())


def test_max_order_is_checked():
    path = solve_path(WP, TAU, START, END, kind="piecewise")
    with pytest.raises(ValueError, match="max_order"):
        tau_derivatives(path, GRID, max_order=8)


@pytest.mark.parametrize("kind", ["polynomial", "piecewise"])
def test_velocity_heading_moves_match_central_differences(kind):
    """The velocity heading (orders 0-2) under the waypoint parameters' moves."""
    path = solve_path(WP, TAU, START, END, kind=kind)
    exact = velocity_heading_derivatives(path, GRID)
    fd = _differences(kind, lambda p: velocity_heading(p).derivatives(GRID, 2))
    for r in range(3):
        np.testing.assert_allclose(exact[:, r], fd[:, r], rtol=0,
                                   atol=1e-5 * np.abs(fd[:, r]).max())


@pytest.mark.parametrize("kind", ["polynomial", "piecewise"])
def test_velocity_heading_moves_at_rest_match_central_differences(kind):
    """From rest (four planar orders pinned to zero) the heading's moves are smooth up to
    tau = 0: the direction there comes from the velocity's Taylor series, not from a velocity
    of size tau^4 that is mostly round-off (central differences at tau = 0 did not converge)."""
    rest = np.zeros((4, 3))
    path = solve_path(WP, TAU, rest, END, kind=kind)
    exact = velocity_heading_derivatives(path, GRID)
    fd = _differences(kind, lambda p: velocity_heading(p).derivatives(GRID, 2), start=rest)
    for r, tol in enumerate((1e-5, 1e-4, 1e-3)):
        np.testing.assert_allclose(exact[:, r], fd[:, r], rtol=0,
                                   atol=tol * np.abs(fd[:, r]).max())
