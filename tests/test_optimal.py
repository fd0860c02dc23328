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
