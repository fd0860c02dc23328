"""The direct minimum-time refinement (planners.direct, PlanOptions(method="direct"))."""

import casadi as ca
import numpy as np
import pytest
from scipy.interpolate import BSpline

from planners.direct import DEGREE, SplineTrajectory, _thrust_function, refine_min_time
from planners.errors import PlannerError
from planners.optimal import solve_time_optimal
from planners.planner import PlanOptions, plan
from planners.trajectory import load_trajectory
from quadrace_env.course import load_course
from quadrace_env.flatness import inverse_dynamics
from quadrace_env.vehicle import load_vehicle


@pytest.mark.parametrize("yaw", [0.0, 0.7])
def test_symbolic_thrusts_equal_the_flatness_map(vehicle, yaw):
    """The CasADi copy of the inverse dynamics IPOPT differentiates is the numpy one."""
    f = _thrust_function(ca, vehicle, yaw)
    rng = np.random.default_rng(3)
    a, j, s = rng.normal(0, 3, (50, 3)), rng.normal(0, 10, (50, 3)), rng.normal(0, 60, (50, 3))
    ours = np.asarray(f.map(50)(a.T, j.T, s.T)).T
    ref = inverse_dynamics(a, j, s, yaw, vehicle=vehicle).thrusts
    np.testing.assert_allclose(ours, ref, rtol=1e-10, atol=1e-10)


def _two_legs(vehicle):
    rng = np.random.default_rng(0)
    knots = np.r_[np.zeros(DEGREE + 1), [0.3, 0.6], np.ones(DEGREE + 1)]
    n = len(knots) - DEGREE - 1
    legs = tuple(BSpline(knots, rng.normal(0, 1, (n, 3)), DEGREE) for _ in range(2))
    return SplineTrajectory(legs, np.array([1.5, 2.0]), vehicle, yaw_angle=0.3)


def test_spline_trajectory_derivatives_stretch_and_npz_round_trip(tmp_path):
    veh = load_vehicle("standard")
    tr = _two_legs(veh)
    assert tr.duration == pytest.approx(3.5)
    t = np.linspace(0.05, 1.45, 50)  # inside the first leg: finite differences of each order
    h = 1e-5
    p0, p1, pm = tr.evaluate(t), tr.evaluate(t + h), tr.evaluate(t - h)
    for lo, hi in (("pos", "vel"), ("vel", "acc"), ("acc", "jerk"), ("jerk", "snap")):
        fd = (getattr(p1, lo) - getattr(pm, lo)) / (2 * h)
        np.testing.assert_allclose(fd, getattr(p0, hi), rtol=1e-4, atol=1e-4)
    np.testing.assert_array_equal(p0.yaw, 0.3)
    # second leg starts at t = 1.5 with its own polynomial
    leg2 = tr.evaluate(np.array([1.5 + 0.2 * 2.0]))
    np.testing.assert_allclose(leg2.pos[0], tr.splines[1](0.2))
    # flying the same path k times slower: x^(r) scales by k^-r
    k = 1.5
    sl = tr.stretched(k)
    q = sl.evaluate(k * t)
    for r, name in enumerate(("pos", "vel", "acc", "jerk", "snap")):
        np.testing.assert_allclose(getattr(q, name), getattr(p0, name) / k**r, rtol=1e-12,
                                   atol=1e-12)
    tr.save(tmp_path / "legs.npz")
    back = load_trajectory(tmp_path / "legs.npz")
    assert back.duration == pytest.approx(tr.duration)
    tt = np.linspace(0, tr.duration, 300)
    np.testing.assert_allclose(back.evaluate(tt).pos, tr.evaluate(tt).pos, atol=1e-6)


@pytest.fixture(scope="module")
def direct_81():
    course = load_course("thesis-8.1")
    return course, plan(course, PlanOptions(method="direct"))


@pytest.mark.slow
def test_direct_plan_within_15_percent_of_the_time_optimal_lap(direct_81, tmp_path):
    """Beyond the thesis (issue goal): lap <= 1.15 x the full-model time-optimal lap."""
    course, res = direct_81
    thesis_fixed = plan(course, PlanOptions(method="bspline", n_values=12, stage3=False,
                                            optimise_path=False, max_iter=30)).lap_time
    assert res.lap_time < 0.85 * min(thesis_fixed, 15.18)
    opt = solve_time_optimal(course, warm_start=res.trajectory)
    assert opt.status == "verified"
    assert opt.lap_time < res.lap_time <= 1.15 * opt.lap_time
    assert [s.name for s in res.stages] == ["boundary", "direct"]
    # the independent re-check, from the saved file at 1 kHz
    res.trajectory.save(tmp_path / "direct.npz")
    saved = load_trajectory(tmp_path / "direct.npz")
    t = np.arange(0.0, saved.duration, 1e-3)
    p = saved.evaluate(t)
    thr = inverse_dynamics(p.acc, p.jerk, p.snap, p.yaw, p.yaw_rate, p.yaw_acc,
                           vehicle=load_vehicle("standard")).thrusts
    assert thr.min() >= -1e-6 and thr.max() <= 12.0 + 1e-6
    assert course.passages(p.pos).count == len(course.gates)
    assert not course.in_collision(p.pos).any()
    # the start's conditions (at rest, all derivatives zero) and the finish position
    p_end = res.trajectory.evaluate(np.array([0.0, res.lap_time]))
    np.testing.assert_allclose(p_end.pos[0], course.start.position, atol=1e-6)
    for name in ("vel", "acc", "jerk", "snap"):
        np.testing.assert_allclose(getattr(p_end, name)[0], 0.0, atol=1e-5)
    np.testing.assert_allclose(p_end.pos[1], course.finish.position, atol=1e-6)


@pytest.mark.slow
def test_flying_start_gets_graded_knots_and_a_short_thrust_ramp():
    """thesis-6.2 starts at 4 m/s with acceleration, jerk and snap 0: knots at 1/2 ... 1/16
    of the first interval (9.60 s without them, 8.86 s with); a start at rest keeps uniform
    knots (thesis-8.1, where they made IPOPT diverge)."""
    course = load_course("thesis-6.2")
    res = plan(course, PlanOptions(method="direct"))
    first = np.unique(res.trajectory.splines[0].t)
    h = np.diff(first)
    np.testing.assert_allclose(h[:5] / h[5], [1 / 16, 1 / 16, 1 / 8, 1 / 4, 1 / 2], rtol=1e-9)
    np.testing.assert_allclose(h[5:], h[5], rtol=1e-9)
    assert res.lap_time < 9.2
    assert res.check.cost == 0.0 and res.check.thrusts.max() <= 12.0
    p0 = res.trajectory.evaluate(np.array([0.0]))
    np.testing.assert_allclose(p0.vel[0], course.start.velocity, atol=1e-6)
    for name in ("acc", "jerk", "snap"):
        np.testing.assert_allclose(getattr(p0, name)[0], 0.0, atol=1e-4)


@pytest.mark.slow
def test_direct_plan_is_smooth_to_snap_across_the_gate_joints(direct_81):
    course, res = direct_81
    tr = res.trajectory
    assert len(tr.splines) == len(course.gates) + 1
    h = np.diff(np.unique(tr.splines[0].t))  # a start at rest: uniform knots
    np.testing.assert_allclose(h, h[0], rtol=1e-9)
    for e in tr.edges[1:-1]:
        a, b = tr.evaluate(np.array([e - 1e-9])), tr.evaluate(np.array([e + 1e-9]))
        for name in ("pos", "vel", "acc", "jerk", "snap"):
            np.testing.assert_allclose(getattr(a, name), getattr(b, name), atol=1e-4)
        # each joint lies on a gate plane inside its opening
        loc = [g.local(a.pos[0]) for g in course.gates]
        assert min(abs(x[0]) for x in loc) < 1e-6


def test_direct_needs_fixed_heading_and_whole_lap_limits():
    with pytest.raises(ValueError, match="direct.*fixed heading"):
        PlanOptions(method="direct", heading="velocity")
    with pytest.raises(ValueError, match="limit_interval"):
        PlanOptions(method="direct", max_speed=3.0, limit_interval=(0.2, 0.8))


def test_direct_start_must_pass_every_gate():
    course = load_course("thesis-8.1")
    veh = load_vehicle("standard")
    knots = np.r_[np.zeros(DEGREE + 1), np.ones(DEGREE + 1)]
    line = np.linspace(course.start.position, course.finish.position, DEGREE + 1)
    straight = SplineTrajectory((BSpline(knots, line, DEGREE),), np.array([5.0]), veh,
                                course=course)
    with pytest.raises(PlannerError, match="misses gate 1") as err:
        refine_min_time(course, straight, vehicle=veh)
    assert err.value.status == "gates"
    with pytest.raises(ValueError, match="start_knots"):
        refine_min_time(course, straight, vehicle=veh, start_knots=-1)


def test_speed_and_acceleration_bounds_build_and_report(direct_81):
    """The 8.3 bounds enter the NLP (a structurally zero row once broke its construction);
    one IPOPT iteration without re-solves cannot satisfy them and says so, naming the fix."""
    course, res = direct_81
    veh = load_vehicle("standard")
    with pytest.raises(PlannerError, match="still violates a limit") as err:
        refine_min_time(course, res.trajectory, vehicle=veh, max_speed=3.0, max_accel=1.5,
                        max_iter=1, cuts=0)
    assert err.value.status == "infeasible"
