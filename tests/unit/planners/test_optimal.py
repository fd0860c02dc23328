import builtins

import numpy as np
import pytest

from planners.errors import PlannerError
from planners.optimal import solve_time_optimal
from planners.planner import PlanOptions, plan
from quadrace_env.course import load_course
from quadrace_env.dynamics import QuadState, step
from quadrace_env.rotations import orthonormalize
from quadrace_env.vehicle import load_vehicle

FAST = dict(n_values=8, samples=200, path_rounds=1, max_iter=60)


@pytest.fixture(scope="module")
def solved():
    course = load_course("thesis-5.2-single-gate")
    warm = plan(course, PlanOptions(**FAST))
    return course, warm, solve_time_optimal(course, warm_start=warm.trajectory,
                                            nodes_per_segment=15)


def test_time_optimal_bounds_the_planner_and_is_verified(solved):
    course, warm, res = solved
    assert res.status == "verified", res.check
    assert res.lap_time < warm.lap_time
    # the point-mass relaxation is looser still (a lower bound of the full model)
    assert res.point_mass_lap_time <= res.lap_time * (1 + 1e-3)
    assert np.all(res.thrusts >= -1e-6) and np.all(res.thrusts <= 12 + 1e-6)
    np.testing.assert_allclose(np.linalg.norm(res.quat, axis=1), 1.0, atol=1e-9)
    assert res.check["gates_passed"] == 1 and not res.check["collision"]


def test_independent_resimulation(solved):
    """Our own 2 kHz re-simulation of the thrusts ends at the finish through the gate."""
    course, _, res = solved
    v = load_vehicle("standard")
    s = QuadState(res.pos[0], res.vel[0], orthonormalize(res.rotation[0]), res.omega[0],
                  res.thrusts[0])
    pts = [s.pos]
    for k in range(len(res.thrusts)):
        h = res.t[k + 1] - res.t[k]
        n = int(np.ceil(h * 2000))
        for _ in range(n):
            s = step(s, res.thrusts[k], h / n, vehicle=v)
            pts.append(s.pos)
    pts = np.array(pts)
    assert course.passages(pts).count == 1
    assert not course.gate_collisions(pts).any()
    assert np.linalg.norm(pts[-1] - course.finish.position) < 0.1


def test_missing_casadi_is_a_clear_error(monkeypatch):
    real = builtins.__import__

    def fake(name, *a, **k):
        if name == "casadi":
            raise ImportError("no casadi")
        return real(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", fake)
    with pytest.raises(PlannerError, match="pip install 'quadrace\\[optimal\\]'") as info:
        solve_time_optimal(load_course("thesis-5.2-single-gate"))
    assert info.value.status == "missing_dependency"


def test_multistart_keeps_best_and_reports_starts(solved):
    from planners.optimal import solve_multistart

    course, warm, single = solved
    res = solve_multistart(course, warm_start=warm.trajectory, nodes_per_segment=15,
                           initial_yaws_deg=(0.0, 180.0))
    assert [s["initial_yaw_deg"] for s in res.check["starts"]] == [0.0, 180.0]
    laps = [s["lap_time_s"] for s in res.check["starts"] if s["status"] == "verified"]
    assert res.status == "verified" and res.lap_time == pytest.approx(min(laps))


def test_optimal_cli(tmp_path):
    import json
    import subprocess
    import sys

    warm = tmp_path / "w.npz"
    plan(load_course("thesis-5.2-single-gate"), PlanOptions(**FAST)).trajectory.save(warm)
    out = tmp_path / "opt.npz"
    res = subprocess.run([sys.executable, "-m", "planners", "optimal", "--course",
                          "thesis-5.2-single-gate", "--warm-start", str(warm), "--starts", "0",
                          "--nodes", "15", "--out", str(out)],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    line = json.loads(res.stdout.strip().splitlines()[-1])
    assert line["status"] == "verified" and line["lap_time_s"] > line["point_mass_lap_time_s"] - 1e-3
    data = np.load(out)
    for k in ("t", "pos", "vel", "thrusts", "quat", "R", "omega"):
        assert k in data.files
    assert data["R"].shape == (len(data["t"]), 3, 3)


def test_body_rate_bound_is_respected(solved):
    course, warm, free = solved
    res = solve_time_optimal(course, warm_start=warm.trajectory, nodes_per_segment=15,
                             max_rate=2.0)
    assert res.status == "verified"
    assert np.abs(res.omega).max() <= 2.0 + 1e-6
    assert res.lap_time >= free.lap_time - 1e-3  # a tighter problem is not faster


def test_a_rotor_limit_binds_and_slows_the_lap(solved):
    """`planners optimal --thrust-limit`'s vehicle: rotors within the limit, a slower lap."""
    course, warm, full = solved
    limit = 11.4
    assert full.thrusts.max() > limit  # the free lap uses more: the limit must bind
    veh = load_vehicle("standard").with_rotor_limit(limit, "--thrust-limit")
    res = solve_time_optimal(course, warm_start=warm.trajectory, nodes_per_segment=15,
                             vehicle=veh)
    assert res.status == "verified"
    assert res.thrusts.max() <= limit + 1e-6
    assert res.lap_time > full.lap_time
    assert res.point_mass_lap_time > full.point_mass_lap_time  # the collective cap is lower too


@pytest.mark.parametrize("limit", [10.0, 12.5, float("nan")])
def test_a_rotor_limit_outside_hover_and_the_rotor_is_refused(limit):
    veh = load_vehicle("standard")
    with pytest.raises(ValueError, match=r"--thrust-limit .* N: give a rotor limit above the "
                                         r"hover thrust 10.644 N and at most the vehicle's 12 N"):
        veh.with_rotor_limit(limit, "--thrust-limit")


def _heading_vs_velocity(res):
    """Per node: the planar speed and the signed angle of the heading off the planar velocity."""
    b2 = res.rotation[:, :, 1]
    side = b2[:, 0] * res.vel[:, 0] + b2[:, 1] * res.vel[:, 1]
    fwd = b2[:, 1] * res.vel[:, 0] - b2[:, 0] * res.vel[:, 1]
    return np.hypot(res.vel[:, 0], res.vel[:, 1]), np.arctan2(side, fwd), fwd


@pytest.mark.parametrize("tol_deg", [0.0, 15.0])
def test_velocity_heading_bound(solved, tol_deg):
    """The heading follows the planar velocity (within the tolerance) at every node; the bound
    sits above the free-heading one, and exact following is slower than the 15-degree cone."""
    course, warm, free = solved
    res = solve_time_optimal(course, warm_start=warm.trajectory, nodes_per_segment=15,
                             heading="velocity", heading_tol_deg=tol_deg, warm_stretch=1.0,
                             min_planar_speed=0.5)
    assert res.status == "verified", res.check
    speed, angle, fwd = _heading_vs_velocity(res)
    moving = speed > 1e-3
    assert moving[1:].all()
    assert np.abs(angle[moving]).max() <= np.radians(tol_deg) + 1e-5
    late = res.t >= 1.0  # min_planar_speed, ramped up over the first second
    assert fwd[late].min() >= 0.5 - 1e-6
    assert np.all(fwd[~late][1:] >= 0.5 * res.t[~late][1:] - 1e-6)
    assert res.lap_time >= free.lap_time - 1e-3
    if tol_deg == 0.0:
        cone = solve_time_optimal(course, warm_start=warm.trajectory, nodes_per_segment=15,
                                  heading="velocity", heading_tol_deg=15.0, warm_stretch=1.0,
                                  min_planar_speed=0.5)
        assert cone.lap_time <= res.lap_time + 1e-3


def test_velocity_yaw_closed_form():
    """Warm-start heading: a circle flown at 2 rad/s has psi = 2 t + pi/2, psi' = 2, psi'' = 0;
    a straight line from rest keeps the first moving sample's direction."""
    from planners.optimal import warm_start_yaw

    t = np.linspace(0.0, 1.0, 11)
    w = 2.0
    vel = np.stack([-w * np.sin(w * t), w * np.cos(w * t), 0 * t], axis=1)
    acc = np.stack([-w**2 * np.cos(w * t), -w**2 * np.sin(w * t), 0 * t], axis=1)
    jerk = np.stack([w**3 * np.sin(w * t), -w**3 * np.cos(w * t), 0 * t], axis=1)
    yaw, rate, yacc = warm_start_yaw(vel, acc, jerk)
    np.testing.assert_allclose(yaw, w * t + np.pi / 2, atol=1e-12)
    np.testing.assert_allclose(rate, w, atol=1e-12)
    np.testing.assert_allclose(yacc, 0.0, atol=1e-12)
    line = np.outer(t**2, [1.0, -1.0, 0.0])
    yaw, rate, _ = warm_start_yaw(line, line, line)
    np.testing.assert_allclose(yaw, -np.pi / 4, atol=1e-12)
    np.testing.assert_allclose(rate, 0.0, atol=1e-12)


def test_velocity_heading_arguments_are_checked():
    course = load_course("thesis-5.2-single-gate")
    with pytest.raises(ValueError, match="heading_tol_deg"):
        solve_time_optimal(course, heading="velocity", heading_tol_deg=90.0)
    with pytest.raises(ValueError, match="min_planar_speed"):
        solve_time_optimal(course, heading="velocity", min_planar_speed=float("nan"))
    with pytest.raises(ValueError, match="warm_stretch"):
        solve_time_optimal(course, heading="velocity", warm_stretch=0.5)
    with pytest.raises(ValueError, match="'free', 'fixed' or 'velocity'"):
        solve_time_optimal(course, heading="camera")


def test_time_optimal_lap_keeps_out_of_a_sphere():
    from tests.unit.planners.courses import on_the_path, sphere_course

    course = sphere_course(on_the_path())
    warm = plan(course, PlanOptions(n_values=8, samples=200, path_rounds=1, max_iter=60))
    r = solve_time_optimal(course, warm_start=warm.trajectory, nodes_per_segment=8, refine=0)
    assert np.isfinite(r.lap_time), r.status
    sph = course.obstacles[0]  # every node outside it by the margin (0.05 m)
    assert np.linalg.norm(r.pos - sph.centre, axis=1).min() >= sph.radius + 0.05 - 1e-6
