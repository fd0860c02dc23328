import numpy as np
import pytest
from scipy.integrate import simpson
from scipy.interpolate import BSpline

from planners.errors import PlannerError
from planners.heading import (
    fixed_heading,
    heading_acceleration_cost,
    optimise_heading,
    velocity_angle,
    velocity_heading,
)
from planners.random_paths import random_planar_waypoints
from planners.tau import optimise_tau
from planners.virtual import solve_path

TOL = 0.2618


def circle_path():
    # two revolutions of a circle-ish path through many waypoints (piecewise for conditioning)
    ang = np.linspace(0, 4 * np.pi, 17)
    wp = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], axis=-1) * 5.0
    return solve_path(wp, np.linspace(0, 1, len(wp)), kind="piecewise")


def mc_paths(n, seed=11):
    rng = np.random.default_rng(seed)
    return [optimise_tau(random_planar_waypoints(rng)).path for _ in range(n)]


def test_fixed_heading():
    h = fixed_heading(0.3)
    d = h.derivatives(np.linspace(0, 1, 7))
    np.testing.assert_array_equal(d[0], 0.3)
    np.testing.assert_array_equal(d[1:], 0.0)


def test_velocity_angle_unwrapped_and_matches_atan2():
    p = circle_path()
    tau = np.linspace(0, 1, 3001)
    th = velocity_angle(p, tau)
    assert np.abs(np.diff(th)).max() < 0.1  # no 2 pi jumps
    assert th[-1] - th[0] > 3.5 * np.pi  # two revolutions
    v = p(tau, 1)
    np.testing.assert_allclose(np.cos(th), v[:, 0] / np.hypot(v[:, 0], v[:, 1]), atol=1e-12)


def test_zero_velocity_rule():
    wp = np.array([[0, 0, 0], [3, 3, 0], [6, 0, 0.0]])
    rest = np.zeros((4, 3))
    p = solve_path(wp, np.array([0, 0.5, 1.0]), rest, rest)
    tau = np.linspace(0, 1, 201)
    th = velocity_angle(p, tau)
    # at rest at both ends: the limit direction just inside the domain, continuous with its
    # neighbours (5.3.1's hold-the-neighbour rule is the fallback)
    assert abs(th[0] - th[1]) < 1e-2
    assert abs(th[-1] - th[-2]) < 1e-2
    # at rest with four orders pinned the direction is the fifth derivative's (its limit)
    p5 = p.derivatives(np.array([0.0, 1.0]), 5)[5]
    gap = th[[0, -1]] - np.arctan2(p5[:, 1], p5[:, 0])
    np.testing.assert_allclose(np.angle(np.exp(1j * gap)), 0.0, atol=1e-9)
    prof = velocity_heading(p)
    np.testing.assert_allclose(prof(tau[5:-5]), th[5:-5], atol=1e-3)


@pytest.mark.parametrize("method", ["qp", "penalty"])
def test_optimised_heading_inside_band_and_clamped(method):
    p = mc_paths(1)[0]
    res = optimise_heading(p, tol=TOL, n_knots=18, method=method)
    tau = np.linspace(0, 1, 20001)
    th = res.profile(tau)
    target = velocity_angle(p, tau)
    excess = np.abs(th - target).max() - TOL
    if method == "qp":
        assert excess <= 1e-9  # hard constraints: no violation at all on a dense check
    else:
        assert excess <= 1e-3  # penalty method: small violations are possible (5.3.2)
    d = res.profile.derivatives(np.array([0.0]))
    assert d[0, 0] == pytest.approx(target[0])
    np.testing.assert_allclose(d[1:, 0], 0.0, atol=1e-9)
    assert res.cost < res.initial_cost
    assert isinstance(res.profile.spline, BSpline) and res.profile.spline.k == 6


def test_cost_is_exact():
    p = mc_paths(1, seed=4)[0]
    res = optimise_heading(p, tol=TOL, n_knots=12)
    tau = np.linspace(0, 1, 40001)
    dense = simpson(res.profile(tau, 2) ** 2, x=tau)
    assert heading_acceleration_cost(res.profile.spline) == pytest.approx(dense, rel=1e-6)


def test_qp_at_least_as_good_as_penalty_monte_carlo():
    for p in mc_paths(5, seed=21):
        qp = optimise_heading(p, tol=TOL, n_knots=15, method="qp")
        pen = optimise_heading(p, tol=TOL, n_knots=15, method="penalty")
        assert qp.max_violation <= 1e-9
        assert qp.cost <= pen.cost * (1 + 1e-6)
        assert qp.max_violation <= pen.max_violation + 1e-12


def test_infeasible_band_is_reported():
    p = circle_path()
    with pytest.raises(PlannerError, match="no heading spline") as info:
        optimise_heading(p, tol=1e-4, n_knots=4, max_inserted_knots=2)
    assert info.value.status == "heading_infeasible"
    with pytest.raises(ValueError, match="tol"):
        optimise_heading(p, tol=0.0)
