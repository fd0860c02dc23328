"""Sub-Riemannian curves (thesis ch. 3) and RRT (ch. 4)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import quadrace_env  # noqa: F401
from planners.rrt import TABLE_4_1, rrt
from planners.sr_examples import MULTIPLE, SINGLE, TABLE_3_3
from planners.subriemannian import (
    R_S,
    SolveStatus,
    SRTrajectory,
    avoid_obstacles,
    conserved_quantities,
    extremal_flow,
    multiple_velocity_curve,
    single_velocity_curve,
    solve_position,
)

XI1 = [16.6665, -14.1895, 11.5624, 27.9885]  # thesis 3.5.1
XI2 = [0.2574, 3.9942, -0.4156, 19.3300]


@pytest.mark.parametrize("make,xi,kw", [(single_velocity_curve, XI1, SINGLE),
                                        (multiple_velocity_curve, XI2, MULTIPLE),
                                        (single_velocity_curve, [0.4, 0.7, 0.3, 1.0],
                                         {"nu1": 1.0, "c": 1.0})])
def test_closed_form_matches_the_extremal_flow_and_conserves(make, xi, kw):
    curve = make(xi, **kw)
    t = np.linspace(0.0, curve.duration, 40)
    flow = extremal_flow(curve.mu0, t, inv_mass=curve.inv_mass, inv_inertia=curve.inv_inertia)
    np.testing.assert_allclose(flow["pos"], curve.position(t), atol=1e-7)
    np.testing.assert_allclose(flow["rot"], curve.attitude(t), atol=1e-8)
    q = conserved_quantities(flow["mu"], inv_mass=curve.inv_mass, inv_inertia=curve.inv_inertia)
    for name in ("H", "I2", "I3"):  # eqs. 3.12, 3.15, 3.16 along the flow
        np.testing.assert_allclose(q[name], q[name][0], rtol=1e-9, atol=1e-9)
    # the closed-form controls drive the kinematics (3.6): R^T x' = nu, R^T R' = hat(Omega)
    nu, om = curve.controls(t)
    d = curve.derivatives(t, 1)
    r = curve.attitude(t)
    np.testing.assert_allclose(np.einsum("nji,nj->ni", r, d[1]), nu, atol=1e-10)
    dt = 1e-6
    rdot = (curve.attitude(t + dt) - curve.attitude(t - dt)) / (2 * dt)
    omega_hat = np.swapaxes(r, 1, 2) @ rdot
    np.testing.assert_allclose(omega_hat[:, 2, 1], om[:, 0], atol=1e-6)
    np.testing.assert_allclose(omega_hat[:, 0, 2], om[:, 1], atol=1e-6)
    np.testing.assert_allclose(omega_hat[:, 1, 0], om[:, 2], atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(d[1], axis=1), curve.speed, rtol=1e-12)


def test_thesis_optimisation_vectors_reproduce_the_examples():
    c1 = single_velocity_curve(XI1, **SINGLE)
    np.testing.assert_allclose(c1.position([XI1[3]])[0], [6.0, 12.02, 16.07], atol=0.01)
    c2 = multiple_velocity_curve(XI2, **MULTIPLE)
    np.testing.assert_allclose(c2.position([XI2[3]])[0], [-8.0, 2.0, 4.0], atol=2e-3)
    assert c1.inv_mass[1] == c1.inv_mass[2] == 0.0  # no sway/heave in 3.2


@pytest.mark.parametrize("kind,target,w", [("single", [6, 12, 15], SINGLE),
                                           ("multiple", [-8, 2, 4], MULTIPLE)])
def test_parametric_optimisation_from_ones_reaches_the_target(kind, target, w):
    r = solve_position(target, kind=kind, weights=w)
    assert r.status == SolveStatus.CONVERGED and r.position_error < 1e-5
    assert r.xi[3] > 0 and r.solve_time_s < 2.0


def test_unreachable_and_bad_weights_return_a_status():
    r = solve_position([100.0, 0.0, 0.0], kind="single", weights=SINGLE, t_max=5.0)
    assert r.status == SolveStatus.UNREACHED and "not reachable" in r.message
    assert r.position_error > 90  # 5 s at 1 m/s
    bad = solve_position([1.0, 1.0, 1.0], kind="single", weights={"c": -1.0})
    assert bad.status == SolveStatus.INVALID and "c must be" in bad.message


def test_velocity_biased_avoidance_finds_a_collision_free_curve():
    out = avoid_obstacles([6.0, 12.0, 6.0], TABLE_3_3, kind="single", weights=SINGLE, n=12,
                          rng=np.random.default_rng(0))
    best = out["best"]
    assert out["status"] == "converged" and best.position_error < 1e-2
    pts = best.curve.position(np.linspace(0.0, best.curve.duration, 2000))
    d = np.linalg.norm(pts[:, None] - TABLE_3_3[None, :, :3], axis=-1)
    assert np.all(d > TABLE_3_3[:, 3])
    assert out["collision_free"] <= out["reached"] <= out["candidates"] == 12


def test_rrt_reaches_the_goal_collision_free_with_c1_joins():
    r = rrt([5.0, 5.0, 5.0], TABLE_4_1, rng=np.random.default_rng(0))
    assert r.status == "reached" and r.segments >= 1
    traj = r.trajectory
    t = np.linspace(0.0, traj.duration, 4000)
    pos = traj.evaluate(t).pos @ R_S  # NED back to e^s
    np.testing.assert_allclose(pos[-1], [5.0, 5.0, 5.0], atol=1e-2)
    np.testing.assert_allclose(pos[0], 0.0, atol=1e-12)
    d = np.linalg.norm(pos[:, None] - TABLE_4_1[None, :, :3], axis=-1)
    assert np.all(d > TABLE_4_1[:, 3])
    assert traj.length == pytest.approx(r.path_length)
    jumps = traj.continuity()
    assert jumps["position"] < 1e-9 and jumps["velocity"] < 1e-9
    if r.segments > 1:
        assert jumps["acceleration"] > 1e-3
        with pytest.raises(ValueError, match="continuous acceleration"):
            traj.check(4)
    traj.check(1)


def test_rrt_budget_and_bad_input_give_a_status_not_a_hang():
    r = rrt([5.0, 5.0, 5.0], TABLE_4_1, rng=np.random.default_rng(1), goal_bias=0.0,
            max_iterations=3)
    assert r.status == "budget_exhausted" and "within 3 iterations" in r.message
    r = rrt([1.6, 4.4, 1.8], TABLE_4_1, rng=np.random.default_rng(1))
    assert r.status == "invalid_input" and "inside an obstacle" in r.message


def test_a_curve_is_a_reference_track_v0_follows(tmp_path):
    curve = single_velocity_curve([0.5, 0.6, 0.4, 12.0], nu1=2.0, c=20.0)
    traj = SRTrajectory([curve])
    traj.check(4)  # a single curve is smooth
    plan = tmp_path / "sr.npz"
    traj.save(plan)
    end = traj.evaluate([traj.duration]).pos[0]
    course = tmp_path / "open.toml"
    course.write_text(f'name = "open"\n[start]\nposition = [0.0, 0.0, 0.0]\n[finish]\n'
                      f'position = [{end[0]}, {end[1]}, {end[2]}]\n')
    env = gym.make("quadrace/Track-v0", course=str(course), reference=str(plan),
                   disturbance="none", bounds_margin=30.0)
    env.reset(seed=0)
    errors = []
    while True:
        _, _, terminated, truncated, info = env.step(np.zeros(4, np.float32))
        errors.append(info["position_error"])
        if terminated or truncated:
            break
    assert info["success"] and max(errors) < 0.02
