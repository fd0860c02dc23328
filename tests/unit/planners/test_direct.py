"""The direct minimum-time refinement (planners.direct, PlanOptions(method="direct"))."""

from dataclasses import replace

import numpy as np
import pytest
from scipy.interpolate import BSpline, make_lsq_spline

from planners.direct import refine_min_time
from planners.direct_nlp import DEGREE, pinned_fit
from planners.direct_recheck import heading_violation, recheck, settle
from planners.errors import PlannerError
from planners.feasibility import Limits
from planners.optimal import solve_time_optimal
from planners.planner import PlanOptions, plan
from planners.spline_trajectory import SplineTrajectory
from quadrace_env.course import load_course
from quadrace_env.flatness import inverse_dynamics
from quadrace_env.trajectory import load_trajectory
from quadrace_env.vehicle import load_vehicle


def _assert_yaw_rates_are_differences(tr, t, *, tol):
    """yaw_rate and yaw_acc are the central differences of yaw and yaw_rate at ``t``."""
    h = 1e-5
    p0, p1, pm = tr.evaluate(t), tr.evaluate(t + h), tr.evaluate(t - h)
    np.testing.assert_allclose((p1.yaw - pm.yaw) / (2 * h), p0.yaw_rate, rtol=tol, atol=tol)
    np.testing.assert_allclose((p1.yaw_rate - pm.yaw_rate) / (2 * h), p0.yaw_acc, rtol=tol,
                               atol=tol)


def test_velocity_heading_of_a_spline_trajectory():
    """``velocity_heading``: yaw is the planar velocity angle (mod 2 pi), continuous across
    the lap (unwrapped), and its rate and acceleration are its finite differences."""
    veh = load_vehicle("standard")
    two = _two_legs(veh)  # (the random legs do not join smoothly: fly the first one)
    tr = replace(two, splines=two.splines[:1], durations=two.durations[:1],
                 velocity_heading=True)
    t = np.linspace(0.0, tr.duration, 3001)
    p = tr.evaluate(t)
    diff = np.angle(np.exp(1j * (p.yaw - np.arctan2(p.vel[:, 1], p.vel[:, 0]))))
    np.testing.assert_allclose(diff, 0.0, atol=1e-12)
    assert np.max(np.abs(np.diff(p.yaw))) < 0.5  # no 2 pi jumps
    assert np.ptp(p.yaw) > 2.0  # the random path really turns
    _assert_yaw_rates_are_differences(tr, np.linspace(0.05, 1.45, 40), tol=1e-4)
    # stopped (no planar velocity): the angle is held and the rates are zero
    knots = np.r_[np.zeros(DEGREE + 1), np.ones(DEGREE + 1)]
    ctrl = np.zeros((DEGREE + 1, 3))
    ctrl[-1] = [1.0, 1.0, -1.0]  # x0 + c s^5: leaves a rest start along 45 deg
    rest = SplineTrajectory((BSpline(knots, ctrl, DEGREE),), np.array([2.0]), veh,
                            velocity_heading=True)
    q = rest.evaluate(np.array([0.0, 0.5, 1.5]))
    np.testing.assert_allclose(q.yaw, 0.25 * np.pi, atol=1e-12)
    np.testing.assert_allclose(q.yaw_rate, 0.0, atol=1e-12)
    np.testing.assert_allclose(q.yaw_acc, 0.0, atol=1e-9)


def test_pinned_fit_leaves_a_rest_start_along_one_direction():
    """The velocity heading's rest start: the first DEGREE control points are the start, so
    velocity ... snap vanish there and the first knot interval is ``x0 + c s^5`` (one planar
    direction: a defined heading), while the rest still fits the path."""
    knots = np.r_[np.zeros(DEGREE + 1), np.linspace(0, 1, 9)[1:-1], np.ones(DEGREE + 1)]
    s = np.linspace(0.0, 1.0, 400)
    x0 = np.array([1.0, -2.0, -1.5])
    ctrl = np.random.default_rng(1).normal(0.0, 2.0, (len(knots) - DEGREE - 1, 3))
    ctrl[:DEGREE] = x0
    pos = BSpline(knots, ctrl, DEGREE)(s)  # a path that rests at s = 0
    fit = pinned_fit(knots, s, pos, x0)
    np.testing.assert_array_equal(fit.c[:DEGREE], np.broadcast_to(x0, (DEGREE, 3)))
    np.testing.assert_allclose(fit(s), pos, atol=1e-9)  # the path is in the spline space
    for r in range(1, 5):
        np.testing.assert_allclose(fit(0.0, nu=r), 0.0, atol=1e-9)
    first = np.linspace(0.1, 1.0, 20) * knots[DEGREE + 1]
    vel = fit(first, nu=1)
    ang = np.arctan2(vel[:, 1], vel[:, 0])
    np.testing.assert_allclose(ang, np.arctan2(*(fit.c[DEGREE] - x0)[[1, 0]]), atol=1e-9)
    noisy = pos + np.random.default_rng(0).normal(0.0, 1e-3, pos.shape)
    plain = make_lsq_spline(s, noisy, knots, k=DEGREE)
    pinned = pinned_fit(knots, s, noisy, x0)
    assert np.abs(plain.c[:DEGREE] - x0).max() > 1e-5  # a plain fit would not rest exactly
    assert np.abs(pinned(s) - noisy).max() < 5e-3


def test_heading_splines_evaluate_and_the_cone_check():
    """A heading spline per leg gives yaw, rate and acceleration; the cone check's closed form."""
    veh = load_vehicle("standard")
    base = _two_legs(veh)
    knots = base.splines[0].t
    n = len(knots) - DEGREE - 1
    heads = tuple(BSpline(knots, np.linspace(0.0, 1.0, n) + k, DEGREE) for k in range(2))
    tr = replace(base, headings=heads)
    t = np.linspace(0.05, 1.45, 40)
    _assert_yaw_rates_are_differences(tr, t, tol=1e-5)
    p0 = tr.evaluate(t)
    np.testing.assert_allclose(p0.yaw, heads[0](t / 1.5))
    # the check: max(|side| - tan(tol) fwd, floor - fwd) with the (t / ramp)^5 floor
    tol, vmin = np.deg2rad(20.0), 0.5
    got = heading_violation(tr, tol=tol, min_planar_speed=vmin, speed_ramp=2.0, t=t)
    c, si = np.cos(p0.yaw), np.sin(p0.yaw)
    fwd = c * p0.vel[:, 0] + si * p0.vel[:, 1]
    side = -si * p0.vel[:, 0] + c * p0.vel[:, 1]
    ang = np.arctan2(side, fwd)  # the planar velocity's angle from b1d
    inside = (np.abs(ang) <= tol) & (fwd >= vmin * (t / 2.0) ** 5)
    assert inside.any() and (~inside).any()
    np.testing.assert_array_equal(got <= 0, inside)


def test_direct_heading_arguments_are_checked():
    course = load_course("thesis-5.2-single-gate")
    veh = load_vehicle("standard")
    for kw, word in (({"heading": "sideways"}, "heading"), ({"heading_tol": 1.6}, "heading_tol"),
                     ({"min_planar_speed": -1.0}, "min_planar_speed"),
                     ({"speed_ramp": 0.0}, "speed_ramp")):
        args = {"heading": "optimised", **kw}
        with pytest.raises(ValueError, match=word):
            refine_min_time(course, _two_legs(veh), vehicle=veh, **args)
    with pytest.raises(ValueError, match="pi/2"):
        PlanOptions(method="direct", heading="optimised", heading_tol=2.0)
    for bad in (-0.1, float("nan")):
        with pytest.raises(ValueError, match="min_planar_speed must be a speed >= 0"):
            PlanOptions(method="direct", heading="optimised", min_planar_speed=bad)
    for bad in (2, 3.5, True, (), (56, 2)):
        with pytest.raises(ValueError, match="direct_intervals must be an integer >= 3"):
            PlanOptions(method="direct", direct_intervals=bad)
    assert PlanOptions(method="direct", heading="optimised").intervals == (112, 168)
    assert PlanOptions(method="direct", heading="velocity").intervals == (56,)
    assert PlanOptions(method="direct", heading="optimised", direct_intervals=40).intervals == (40,)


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
    """Beyond the thesis: lap <= 1.15 x the full-model time-optimal lap."""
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


@pytest.mark.slow
def test_direct_optimised_heading_stays_in_the_cone_and_beats_bspline(tmp_path):
    """The heading spline optimised with the path: inside the 15-deg cone of the planar velocity
    (checked from the saved file with the flatness map's attitude), above the planar-speed
    floor, within the rotor limits, and faster than the bspline plan it starts from."""
    course = load_course("thesis-8.1")  # ~3.5 min; on thesis-5.2-single-gate IPOPT wandered
    tol = np.deg2rad(15.0)
    res = plan(course, PlanOptions(heading="optimised", heading_tol=tol, method="direct",
                                   direct_intervals=56))  # one of the default's two solves
    names = [s.name for s in res.stages]
    assert names[-1] == "direct" and "boundary" in names
    assert res.lap_time < 0.99 * res.stages[-2].lap_time  # the bspline plan it refined
    res.trajectory.save(tmp_path / "heading.npz")
    saved = load_trajectory(tmp_path / "heading.npz")
    t = np.arange(0.0, saved.duration, 1e-3)
    p = saved.evaluate(t)
    out = inverse_dynamics(p.acc, p.jerk, p.snap, p.yaw, p.yaw_rate, p.yaw_acc,
                           vehicle=load_vehicle("standard"))
    assert out.thrusts.min() >= -1e-6 and out.thrusts.max() <= 12.0 + 1e-6
    assert course.passages(p.pos).count == len(course.gates)
    b2 = out.rot[:, :, 1]
    heading = np.arctan2(-b2[:, 0], b2[:, 1])  # b1d: the horizontal direction normal to b2
    vang = np.arctan2(p.vel[:, 1], p.vel[:, 0])
    off = np.abs(np.angle(np.exp(1j * (vang - heading))))
    moving = np.hypot(p.vel[:, 0], p.vel[:, 1]) > 1e-3
    assert off[moving].max() <= tol + 1e-4
    fwd = np.cos(heading) * p.vel[:, 0] + np.sin(heading) * p.vel[:, 1]
    floor = res.options.min_planar_speed
    assert np.all(fwd[t >= 2.0] >= floor - 1e-4)  # the floor after its 2-s ramp
    assert abs(p.yaw_rate[0]) < 1e-6  # at rest at the start


def test_direct_needs_whole_lap_limits():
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


def test_a_violation_left_by_the_cuts_is_cleared_by_the_least_re_timing():
    """settle flies the same path 1 -+ 1e-6 * 2^k times as long, the first that passes the
    re-check (the h-shape optimised plan once ended 5.4e-5 N over), and gives up past 2 %.

    On a rest-to-rest line 20 m above thesis-8.1's gates (no collision) the thrust peak falls
    as the lap slows, so the least slower factor clears a limit set just under it."""
    course = load_course("thesis-8.1")
    veh = load_vehicle("standard")
    knots = np.r_[np.zeros(DEGREE + 1), np.ones(DEGREE + 1)]
    a, b = np.array([0.0, 0.0, -20.0]), np.array([10.0, 0.0, -20.0])
    line = np.array([a, a, a, b, b, b])  # at rest at both ends to the acceleration
    tr = SplineTrajectory((BSpline(knots, line, DEGREE),), np.array([5.0]), veh, course=course)
    top = float(recheck(tr, course, Limits.for_vehicle(veh), 1000.0).feasibility.thrusts.max())
    tight = Limits.for_vehicle(replace(veh, thrust_max=top - 2e-5))
    before = recheck(tr, course, tight, 1000.0)
    assert before.violation.max() > 0 and not before.hits.any()
    timed, check, factor = settle(tr, course, tight, 1000.0, None, before)
    assert 1.0 < factor <= 1.02
    assert not np.any(check.violation > 0)
    assert float(check.feasibility.thrusts.max()) <= top - 2e-5
    assert timed.duration == pytest.approx(factor * tr.duration, rel=1e-12)
    t = np.linspace(0.0, tr.duration, 200)
    np.testing.assert_allclose(timed.evaluate(factor * t).pos, tr.evaluate(t).pos, atol=1e-12)
    delta = factor - 1.0
    if delta > 1.5e-6:  # the step before, both ways, still violates: the least re-timing
        for f in (1.0 - delta / 2, 1.0 + delta / 2):
            assert recheck(tr.stretched(f), course, tight, 1000.0).violation.max() > 0
    hopeless = Limits.for_vehicle(replace(veh, thrust_max=top - 1.0))  # under hover: no timing
    check = recheck(tr, course, hopeless, 1000.0)
    same, again, factor = settle(tr, course, hopeless, 1000.0, None, check)
    assert factor == 1.0 and same is tr and again is check


def test_single_thread_blas_limits_both_blas_libraries_and_restores_them():
    """numpy/scipy's OpenBLAS (threadpoolctl) and CasADi's bundled one (IPOPT's linear solver)
    run one thread inside, nested too, and get their own counts back after."""
    from threadpoolctl import threadpool_info

    from planners.threads import casadi_openblas, single_thread_blas

    lib = casadi_openblas()
    assert lib is not None  # the dev extra installs CasADi, which bundles it
    lib.openblas_set_num_threads(2)
    casadi_before = lib.openblas_get_num_threads()  # 2, or fewer on a one-core machine
    before = [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]
    with single_thread_blas():
        with single_thread_blas():
            assert lib.openblas_get_num_threads() == 1
        assert {i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"} == {1}
        assert lib.openblas_get_num_threads() == 1
        a = np.random.default_rng(0).normal(size=(200, 200))
        np.testing.assert_allclose(a @ np.linalg.inv(a), np.eye(200), atol=1e-8)
    assert [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"] == before
    assert lib.openblas_get_num_threads() == casadi_before


def test_yaw_inertia_scaling_keeps_the_other_moments_and_stays_positive_definite(vehicle):
    """``yaw_inertia_scaled``: ``J_33`` times the factor, ``J_11``/``J_22`` kept, a product of
    inertia with the third axis times its square root; factor 1 is the vehicle itself."""
    from planners.planner import yaw_inertia_scaled

    assert yaw_inertia_scaled(vehicle, 1.0) is vehicle
    light = yaw_inertia_scaled(vehicle, 0.3)
    np.testing.assert_allclose(np.diag(light.inertia),
                               np.diag(vehicle.inertia) * [1.0, 1.0, 0.3], rtol=1e-15)
    np.testing.assert_allclose(light.inertia_inv @ light.inertia, np.eye(3), atol=1e-12)
    tilted = replace(vehicle, inertia=np.array([[0.08, 0.0, 0.01], [0.0, 0.09, 0.0],
                                                [0.01, 0.0, 0.14]]))
    scaled = yaw_inertia_scaled(tilted, 0.25).inertia
    assert scaled[2, 2] == pytest.approx(0.035) and scaled[0, 2] == pytest.approx(0.005)
    assert scaled[0, 0] == 0.08 and np.all(np.linalg.eigvalsh(scaled) > 0)


class _Leg:
    def __init__(self, duration, slow=1.0):
        self.duration, self.slow = duration, slow

    def stretched(self, factor):
        return _Leg(self.duration * factor, self.slow * factor)


def test_velocity_heading_continues_in_the_yaw_inertia(monkeypatch, vehicle):
    """The velocity heading's refinement: one solve per ``VELOCITY_YAW_STEPS`` factor, ``J_33``
    scaled by it, each from the last one's trajectory; the last is the vehicle itself and is
    returned with the iterations summed. An unconverged step restarts from its start flown
    slower; any other failure names the step."""
    from planners import planner as pp
    from planners.direct import DirectResult

    calls = []

    def fake(course, start, *, vehicle, intervals, unconverged="continue", **kw):
        calls.append((start, vehicle.inertia[2, 2], unconverged))
        if fail.get(len(calls)) is not None:
            raise PlannerError("stopped", status=fail[len(calls)])
        return DirectResult(_Leg(start.duration + 1.0), "Solve_Succeeded", 10, 2, 1.0, 0.5, None)

    monkeypatch.setattr(pp, "refine_min_time", fake)
    kw = dict(vehicle=vehicle, heading="velocity")
    opt = PlanOptions(method="direct", heading="velocity")
    fail: dict = {}
    first = _Leg(20.0)
    res, note = pp.refine_direct(None, first, opt, kw, 56)
    steps = pp.VELOCITY_YAW_STEPS
    assert steps[-1] == 1.0 and list(steps) == sorted(steps)
    np.testing.assert_allclose([c[1] for c in calls], np.multiply(steps, vehicle.inertia[2, 2]))
    assert calls[0][0] is first
    for (start, *_), (prev, *_) in zip(calls[1:], calls[:-1], strict=True):
        assert start.duration == prev.duration + 1.0  # from the previous step's result
    assert res.trajectory.duration == 20.0 + len(steps)
    assert (res.iterations, res.solves, res.wall_time) == (10 * len(steps), 2 * len(steps),
                                                           float(len(steps)))
    assert note.startswith("; yaw-inertia continuation J_33 x 0.1: 21.00 s")
    # step 2 unconverged: its retry (call 3) is from step 2's start flown slower
    calls.clear()
    fail = {2: "unconverged"}
    res, note = pp.refine_direct(None, first, opt, kw, 56)
    assert calls[2][0].slow == pp.VELOCITY_RETRY_STRETCH and calls[2][2] == "continue"
    assert calls[2][1] == calls[1][1] == pytest.approx(steps[1] * vehicle.inertia[2, 2])
    assert f"J_33 x {steps[1]:g}, from its start flown" in note
    calls.clear()
    fail = {3: "infeasible"}
    with pytest.raises(PlannerError, match=f"continuation at J_33 x {steps[2]:g}: stopped"):
        pp.refine_direct(None, first, opt, kw, 56)


def test_direct_goes_round_a_sphere_and_reports_ipopt_convergence():
    from tests.unit.planners.courses import on_the_path, sphere_course

    course = sphere_course(on_the_path())
    r = plan(course, PlanOptions(method="direct"))
    p = r.trajectory.evaluate(np.arange(0.0, r.lap_time, 1e-3)).pos
    assert not course.in_collision(p).any() and course.passages(p).count == 2
    last = r.stages[-1]
    assert last.name == "direct" and "IPOPT" in last.solver
    assert last.converged == last.message.startswith(("Solve_Succeeded",
                                                      "Solved_To_Acceptable_Level"))
