import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from planners.direct import DirectResult
from planners.errors import PlannerError
from planners.planner import VELOCITY_YAW_STEPS, PlanOptions, make_context, plan
from planners.virtual import solve_path
from quadrace_env.course import course_from_dict, load_course
from quadrace_env.flatness import inverse_dynamics
from quadrace_env.trajectory import load_trajectory
from quadrace_env.vehicle import load_vehicle

FAST = dict(n_values=8, samples=200, path_rounds=1, max_iter=60)


@pytest.fixture(scope="module")
def single_gate_plan():
    return plan(load_course("thesis-5.2-single-gate"), PlanOptions(**FAST))


def recheck(traj, vehicle, course):
    t = np.arange(0.0, traj.duration, 1e-3)
    p = traj.evaluate(t)
    f = inverse_dynamics(p.acc, p.jerk, p.snap, p.yaw, p.yaw_rate, p.yaw_acc,
                         vehicle=vehicle).thrusts
    return f, p


def test_plan_is_feasible_collision_free_and_passes(single_gate_plan):
    r = single_gate_plan
    course = load_course("thesis-5.2-single-gate")
    f, p = recheck(r.trajectory, load_vehicle("standard"), course)
    assert f.min() >= 0.0 and f.max() <= 12.0 + 1e-9
    assert not course.gate_collisions(p.pos).any()
    assert course.passages(p.pos).count == 1
    # start at rest (course), boundary conditions in the time domain
    np.testing.assert_allclose(p.vel[0], 0.0, atol=1e-9)
    np.testing.assert_allclose(p.pos[0], 0.0, atol=1e-9)
    np.testing.assert_allclose(r.trajectory.evaluate(r.lap_time).pos[0], [8, 0, 0], atol=1e-8)
    # the stages never make the lap slower
    times = [s.lap_time for s in r.stages]
    assert all(b <= a + 1e-9 for a, b in zip(times, times[1:], strict=False))
    assert r.lap_time == pytest.approx(r.mapping.duration)


def test_exact_value_jacobian_and_casadi_samples_equal_numpy():
    # the CasADi per-sample map (thrusts, time derivatives) equals the numpy feasibility, and
    # the exact Jacobian of the rows in the mapping values equals scipy's central differences
    from scipy.optimize._numdiff import approx_derivative

    from planners.context import constraint_rows, sample_rows, value_jacobian
    from planners.mapping import make_mapping
    from planners.stages import boundary_stage

    ctx = make_context(load_course("thesis-6.2"), PlanOptions(samples=120, max_speed=9.0,
                                                              max_accel=14.0))
    lam0, lam1, _ = boundary_stage(ctx)
    rng = np.random.default_rng(0)
    values = np.linspace(lam0, lam1, 10) * rng.uniform(1.0, 1.3, 10)
    values[[0, -1]] = lam0, lam1

    def rows(v):
        m = make_mapping("bspline", v)
        return constraint_rows(ctx.feasibility(m), m, ctx.limits)

    feas = ctx.feasibility(make_mapping("bspline", values))
    out = sample_rows(ctx, ctx.basis("bspline", 10, ctx.tau)[0], values, ctx.ders)[0]
    np.testing.assert_allclose(out[:4].T, feas.thrusts, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(out[4:16].reshape(4, 3, -1).transpose(0, 2, 1),
                               feas.states.x[1:], rtol=1e-9, atol=1e-9)
    cols = np.arange(1, 9)
    jac = value_jacobian(ctx, "bspline", values, cols, ctx.tau, ctx.ders)
    ref = approx_derivative(lambda x: rows(np.r_[values[0], x, values[-1]]), values[cols],
                            method="3-point", abs_step=float(np.finfo(float).eps ** (1 / 3)))
    scale = np.abs(ref).max()
    assert scale > 0.1
    np.testing.assert_allclose(jac, ref, atol=1e-5 * scale)
    # the boundary values also scale the path's conditions (eq. 6.9; thesis-6.2 starts moving)
    assert ctx.depends_on_lambda

    def rows_moved(v):
        ctx.set_boundary(v[0], v[-1], reoptimise=False)
        return rows(v)

    ends = np.array([0, 9])
    ref = approx_derivative(lambda x: rows_moved(np.r_[x[0], values[1:9], x[1]]), values[ends],
                            method="3-point", abs_step=1e-5)
    rows_moved(values)
    jac = value_jacobian(ctx, "bspline", values, ends, ctx.tau, ctx.ders,
                         moving=np.array([True, True]))
    np.testing.assert_allclose(jac, ref, atol=1e-6 * np.abs(ref).max())


def test_time_domain_boundary_conditions_thesis_6_2():
    course = load_course("thesis-6.2")
    r = plan(course, PlanOptions(**FAST, stage3=False, optimise_path=False))
    p = r.trajectory.evaluate(np.array([0.0, r.lap_time]))
    np.testing.assert_allclose(p.vel[0], [4.0, -0.8, 0.0], atol=1e-7)  # Table 6.3
    np.testing.assert_allclose(p.acc[0], 0.0, atol=1e-7)
    np.testing.assert_allclose(p.jerk[0], 0.0, atol=1e-6)
    np.testing.assert_allclose(p.vel[1][:2], 0.0, atol=1e-7)
    np.testing.assert_allclose(p.pos[1], [14, -2, 0], atol=1e-7)


def test_save_load_round_trip(single_gate_plan, tmp_path):
    out = tmp_path / "t.npz"
    single_gate_plan.trajectory.save(out)
    tr = load_trajectory(out)
    assert np.diff(tr.arrays["t"]).max() <= 0.01 + 1e-12
    t = np.linspace(0.0, tr.duration, 137)
    a, b = tr.evaluate(t), single_gate_plan.trajectory.evaluate(t)
    np.testing.assert_allclose(a.pos, b.pos, atol=1e-6)
    np.testing.assert_allclose(a.vel, b.vel, atol=1e-5)
    assert tr.meta["layout"] == "standard"
    assert len(tr.gate_times) == 1 and 0 < tr.gate_times[0] < tr.duration


def test_load_rejects_bad_files(tmp_path):
    bad = tmp_path / "bad.npz"
    np.savez(bad, t=np.arange(3.0))
    with pytest.raises(ValueError, match="missing field"):
        load_trajectory(bad)
    with pytest.raises(ValueError, match="does not exist"):
        load_trajectory(tmp_path / "nope.npz")


def test_load_refuses_non_finite_samples(single_gate_plan, tmp_path):
    good = tmp_path / "good.npz"
    single_gate_plan.trajectory.save(good)
    data = dict(np.load(good))
    data["acc"][3, 1] = np.nan
    bad = tmp_path / "nan.npz"
    np.savez(bad, **data)
    with pytest.raises(ValueError, match="field 'acc' has non-finite values"):
        load_trajectory(bad)


def test_options_validated():
    with pytest.raises(ValueError, match="heading"):
        PlanOptions(heading="sideways")
    with pytest.raises(ValueError, match="method"):
        PlanOptions(method="magic")
    with pytest.raises(ValueError, match="mapping_grade"):
        PlanOptions(mapping_grade=0.5)
    with pytest.raises(ValueError, match="mapping_grade"):
        PlanOptions(method="polynomial", mapping_grade=2.0)
    # auto: graded knots for the velocity heading's B-spline mapping only; the thesis: uniform
    assert PlanOptions(heading="velocity").knot_grade == 2.0
    assert PlanOptions().knot_grade == 1.0
    assert PlanOptions(heading="velocity", method="polynomial").knot_grade == 1.0
    assert PlanOptions.thesis(heading="velocity").knot_grade == 1.0


def test_velocity_heading_with_graded_mapping_knots():
    # from a rest start the velocity angle swings while the vehicle is slow; knots crowded
    # towards tau = 0 let lambda fall soon after. Which of the two plans is faster is decided
    # by where SLSQP stops, so it moves with the BLAS kernel (uniform won under Sandybridge):
    # what holds everywhere is the knots and a feasible plan along the velocity angle
    course = load_course("thesis-5.2-single-gate")
    for grade in (1.0, None):
        r = plan(course, PlanOptions(heading="velocity", mapping_grade=grade, **FAST))
        f, p = recheck(r.trajectory, load_vehicle("standard"), course)
        assert f.min() >= 0.0 and f.max() <= 12.0 + 1e-9
        assert course.passages(p.pos).count == 1 and not course.gate_collisions(p.pos).any()
        speed = np.hypot(p.vel[:, 0], p.vel[:, 1])
        moving = speed > 1e-3 * speed.max()
        off = np.angle(np.exp(1j * (np.arctan2(p.vel[:, 1], p.vel[:, 0]) - p.yaw)))[moving]
        assert np.abs(off).max() < 1e-6  # eq. 5.17: the heading is the velocity angle
        gaps = np.diff(np.unique(r.mapping.spline.t))
        if grade is None:  # the default for the velocity heading: u^2, crowded towards tau = 0
            assert np.all(np.diff(gaps) > 0)
        else:
            np.testing.assert_allclose(gaps, gaps[0], rtol=1e-9)


def test_infeasible_course_fails_clearly():
    # a start speed the vehicle cannot turn from before the gate right next to it
    data = {
        "name": "bad",
        "start": {"position": [0.0, 0.0, 0.0], "velocity": [0.0, 0.0, -40.0]},
        "finish": {"position": [2.0, 0.0, 0.0], "velocity": [0.0, 0.0, 0.0]},
    }
    with pytest.raises(PlannerError) as info:
        plan(course_from_dict(data), PlanOptions(**FAST, max_speed=1.0))
    assert info.value.status in ("infeasible", "collision")


def test_cli_plan_and_failure(tmp_path):
    out = tmp_path / "sg.npz"
    cmd = [sys.executable, "-m", "planners", "plan", "--course", "thesis-5.2-single-gate",
           "--layout", "cross", "--heading", "fixed", "--n-values", "8", "--out", str(out)]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    line = json.loads(res.stdout.strip().splitlines()[-1])
    assert line["gates_passed"] == 1 and line["max_rotor_thrust_N"] <= 12.0
    assert out.exists()
    # one progress line per stage on stderr, each with its solver's status
    stages = [ln for ln in res.stderr.splitlines() if ln.startswith("plan: stage ")]
    assert len(stages) == len(line["stage_times_s"]) and all("converged" in ln for ln in stages)
    assert isinstance(line["converged"], bool)
    quiet = subprocess.run(cmd + ["--quiet"], capture_output=True, text=True, timeout=300)
    assert quiet.returncode == 0 and "plan: stage" not in quiet.stderr
    bad = tmp_path / "none.npz"
    res = subprocess.run(cmd[:5] + ["no-such-course", "--out", str(bad)], capture_output=True,
                         text=True, timeout=60)
    assert res.returncode == 1 and "unknown course" in res.stderr
    assert not bad.exists()


def test_direct_plan_refines_a_given_start(single_gate_plan, monkeypatch):
    """plan(start=...) hands that plan's trajectory to the direct refinement and keeps its
    stages; with several knot-interval counts (the optimised heading's default 112 and 168)
    each refines that start and the fastest is kept, a failed one skipped."""
    import types

    import planners.planner as planner_mod

    given = single_gate_plan
    seen = []
    laps = {56: 3.0, 112: 2.5, 168: 2.75, 84: None}

    def fake_refine(course, start, *, intervals, **kw):
        seen.append((start, kw["heading"], intervals))
        if laps[intervals] is None:
            raise PlannerError("no", status="infeasible")
        traj = types.SimpleNamespace(duration=laps[intervals])
        return DirectResult(traj, "Solve_Succeeded", 0, 1, 0.0, 0.0, given.check)

    monkeypatch.setattr(planner_mod, "refine_min_time", fake_refine)
    course = load_course("thesis-5.2-single-gate")
    r = plan(course, PlanOptions(method="direct", heading="optimised"), start=given)
    assert seen == [(given.trajectory, "optimised", 112), (given.trajectory, "optimised", 168)]
    assert [s.name for s in r.stages] == [s.name for s in given.stages] + ["direct"]
    assert r.lap_time == 2.5 and "knot intervals 112: 2.50 s, 168: 2.75 s" in r.stages[-1].message
    seen.clear()  # the velocity heading: from the bspline plan, one solve per yaw-inertia step
    plan(course, PlanOptions(method="direct", heading="velocity", **FAST))
    assert [(h, n) for _, h, n in seen] == [("velocity", 56)] * len(VELOCITY_YAW_STEPS)
    r = plan(course, PlanOptions(method="direct", direct_intervals=(84, 56)), start=given)
    assert r.lap_time == 3.0 and "84: failed" in r.stages[-1].message
    with pytest.raises(PlannerError, match="no"):
        plan(course, PlanOptions(method="direct", direct_intervals=84), start=given)
    with pytest.raises(ValueError, match="start= is for method 'direct'"):
        plan(course, PlanOptions(**FAST), start=given)
    # an unconverged refinement slower than its start is refused, a faster one is kept but
    # reported as not converged
    for lap, ok in ((10 * given.lap_time, False), (0.9 * given.lap_time, True)):
        def stalled(course, start, *, intervals, lap=lap, **kw):
            traj = types.SimpleNamespace(duration=lap)
            return DirectResult(traj, "Maximum_Iterations_Exceeded", 500, 1, 0.0, 0.0,
                                given.check)

        monkeypatch.setattr(planner_mod, "refine_min_time", stalled)
        if ok:
            r = plan(course, PlanOptions(method="direct"), start=given)
            assert not r.converged and not r.stages[-1].converged
        else:
            with pytest.raises(PlannerError, match="ended Maximum_Iterations_Exceeded") as info:
                plan(course, PlanOptions(method="direct"), start=given)
            assert info.value.status == "unconverged"


def test_every_planning_entry_point_runs_with_one_blas_thread(monkeypatch):
    # a multi-threaded BLAS sums in a thread-count-dependent order, and a plan must not depend
    # on the core count: every public planning entry point holds BLAS at one thread
    from threadpoolctl import threadpool_info

    import planners.planner as planner_module
    from planners.direct import refine_min_time
    from planners.heading import optimise_heading
    from planners.optimal import solve_multistart, solve_time_optimal
    from planners.tau import optimise_tau
    from planners.threads import casadi_openblas
    from planners.wsa import centre_waypoints, select_waypoints, simple_waypoints

    seen = []
    stage1 = planner_module.boundary_stage
    lib = casadi_openblas()

    def spy(ctx):
        seen.append({i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"}
                    | {lib.openblas_get_num_threads()})
        return stage1(ctx)

    lib.openblas_set_num_threads(2)
    monkeypatch.setattr(planner_module, "boundary_stage", spy)
    plan(load_course("thesis-5.2-single-gate"), PlanOptions(**FAST))
    assert seen and all(s == {1} for s in seen)
    for fn in (plan, refine_min_time, optimise_heading, solve_time_optimal, solve_multistart,
               optimise_tau, solve_path, select_waypoints, simple_waypoints, centre_waypoints):
        assert getattr(fn, "single_threaded", False), fn.__name__  # threads.single_threaded


def test_stages_report_their_solver_status_and_progress(single_gate_plan):
    lines = []
    r = plan(load_course("thesis-5.2-single-gate"), PlanOptions(**FAST), progress=lines.append)
    assert len(lines) == len(r.stages)
    for st, line in zip(r.stages, lines, strict=True):
        assert st.solver and line == st.line()
        assert ("NOT converged" in line) == (not st.converged)
    assert r.converged == all(st.converged for st in r.stages)
    assert r.stages[0].name == "boundary" and r.stages[0].converged


def test_a_spent_time_budget_names_the_stage():
    with pytest.raises(PlannerError, match="time budget of 0.5 s ran out in stage") as info:
        plan(load_course("thesis-8.1"), PlanOptions(time_budget=0.5, max_accel=0.1))
    assert info.value.status == "budget"
    with pytest.raises(ValueError, match="time_budget must be"):
        PlanOptions(time_budget=0)


def test_plan_goes_round_a_sphere_and_refuses_one_over_a_gate():
    from tests.unit.planners.courses import on_the_path, sphere_course

    course = sphere_course(on_the_path())
    r = plan(course, PlanOptions(**FAST))
    p = r.trajectory.evaluate(np.arange(0.0, r.lap_time, 1e-3))
    assert not course.in_collision(p.pos).any() and course.passages(p.pos).count == 2
    with pytest.raises(PlannerError, match="obstacle 0 .* covers gate 1") as info:
        plan(sphere_course([14.0, 0.3, -2.0]), PlanOptions(**FAST))
    assert info.value.status == "obstacle"


@pytest.mark.parametrize("thesis", [True, False])
def test_an_unbounded_lap_is_refused_not_planned_at_zero_seconds(thesis):
    """A straight line with free ends: both path kinds, whatever the solve's round-off."""
    data = {"name": "gateless", "start": {"position": [0.0, 0.0, 0.0]},
            "finish": {"position": [10.0, 0.0, -1.0]}}
    options = PlanOptions.thesis(**FAST) if thesis else PlanOptions(**FAST)
    with pytest.raises(PlannerError, match="no lower bound") as info:
        plan(course_from_dict(data), options)
    assert info.value.status == "unbounded"
    # a speed bound bounds it: the lap is at least the length over the bound
    r = plan(course_from_dict(data), replace(options, max_speed=5.0))
    assert r.lap_time >= np.hypot(10.0, 1.0) / 5.0 - 1e-9


def test_coefficient_path_stage_is_exact_converged_and_avoids_the_sphere():
    # the path stage on the path's B-spline coefficients (planners.path_nlp): IPOPT reports
    # convergence, the new path still avoids the sphere and passes both gates at 1 kHz
    from tests.unit.planners.courses import on_the_path, sphere_course

    course = sphere_course(on_the_path())
    r = plan(course, PlanOptions(**dict(FAST, max_iter=200), path_variables="coefficients"))
    (stage,) = [s for s in r.stages if s.name == "path"]
    assert stage.solver.startswith("IPOPT") and stage.converged, stage.line()
    assert "rejected" not in stage.message
    before = [s for s in r.stages if s.name == "all"][-1].lap_time
    assert r.lap_time < before
    f, p = recheck(r.trajectory, load_vehicle("standard"), course)
    assert f.min() >= 0.0 and f.max() <= 12.0 + 1e-9
    assert not course.in_collision(p.pos).any() and course.passages(p.pos).count == 2


def test_rejected_coefficient_stage_is_followed_by_the_waypoint_parameter_stage(monkeypatch):
    # a coefficients stage that is rejected keeps the path; the default path stage then runs,
    # so asking for the exact stage never costs the lap the default would have planned
    import planners.planner as planner_module
    from planners.options import StageResult

    def rejected(ctx, values, kind):
        return values, StageResult("path", ctx.mapping(kind, values).duration, 0.0, 0,
                                   "Infeasible_Problem_Detected (rejected: kept the previous "
                                   "path)", False, "IPOPT")

    monkeypatch.setattr(planner_module, "optimise_path", rejected)
    course = load_course("thesis-8.1")
    r = plan(course, PlanOptions(**FAST, path_variables="coefficients"))
    d = plan(course, PlanOptions(**FAST))
    names = [(s.name, s.solver.split()[0]) for s in r.stages]
    assert names[3] == ("path", "IPOPT") and names[4][0] == "path"
    assert names[4][1] != "IPOPT" and len(names) == 5
    assert not r.converged and r.lap_time == pytest.approx(d.lap_time, rel=1e-12)


def test_a_values_stage_that_leaves_its_rows_restarts_and_keeps_a_feasible_iterate():
    """thesis-8.1 with the velocity heading: the interior stage's SLSQP steps far outside the
    thrust rows (1/lambda^2) and stops "Inequality constraints incompatible"; it used to keep
    its 171 s start. Restarted from its fastest feasible iterate it goes on, and a point that is
    not SLSQP's own converged one is never reported as converged."""
    from planners.mapping import boundary_mapping
    from planners.options import accept_tol
    from planners.stages import boundary_stage, optimise_values

    opt = PlanOptions(heading="velocity")
    ctx = make_context(load_course("thesis-8.1"), opt)
    lam0, lam1, s1 = boundary_stage(ctx)
    values = boundary_mapping(lam0, lam1, kind="bspline", grade=ctx.grade,
                              n_values=opt.n_values).values
    free = np.ones(len(values), dtype=bool)
    free[[0, -1]] = False
    out, s2 = optimise_values(ctx, values, free, "bspline", "interior")
    assert s2.lap_time < 0.6 * s1.lap_time
    m = ctx.mapping("bspline", out)
    assert ctx.feasibility(m).cost <= accept_tol(opt)
    if "fastest feasible iterate" in s2.message or "kept the start" in s2.message:
        assert not s2.converged


def test_an_absurd_lap_is_refused_by_the_recheck_not_allocated():
    """A diverged optimiser's 1e12 s lap: a PlannerError, not a 1 kHz grid of 1e15 samples."""
    from planners.context import check_plan
    from planners.mapping import make_mapping

    ctx = make_context(load_course("thesis-6.2"), PlanOptions(samples=60))
    with pytest.raises(PlannerError, match="too long to re-check"):
        check_plan(ctx, make_mapping("bspline", np.full(10, 1e12)))
