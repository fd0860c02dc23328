"""Shipped reference trajectories: exact compact files, re-checked, pinned to the env version."""

from __future__ import annotations

import json
from importlib.resources import files

import gymnasium as gym
import numpy as np
import pytest
from scipy.interpolate import BSpline

import quadrace_env  # noqa: F401  (registers the ids)
from planners.cache import cached_plan, course_digest
from planners.planner import PlanOptions, plan
from planners.references import (
    REFERENCE_SET,
    check_reference,
    load_reference_file,
    references_digest,
    save_reference,
    shipped_reference,
    shipped_reference_path,
)
from planners.reproduce import TABLE_8_2
from quadrace_env.course import course_from_dict, load_course
from quadrace_env.registration import TRACK_REFERENCE_DIGEST
from quadrace_env.vehicle import load_vehicle


def test_the_shipped_set_is_the_pinned_task_of_track_v0():
    # a changed reference is a changed task: register a new Track version for a new digest
    assert references_digest() == TRACK_REFERENCE_DIGEST["quadrace/Track-v0"], (
        "the shipped references changed; that is a new env version (Track-v1): register it "
        "with the new digest in quadrace_env/registration.py")


@pytest.mark.parametrize("spec", REFERENCE_SET, ids=lambda r: r.name)
def test_every_shipped_reference_is_compact_and_passes_the_1khz_recheck(spec, tmp_path,
                                                                        monkeypatch):
    path = shipped_reference_path(spec.course, spec.layout, spec.heading, spec.tag)
    assert path.is_file() and path.stat().st_size <= 200_000
    course = load_course(spec.course)
    traj = load_reference_file(path, course=course)
    meta = traj.meta
    assert (meta["course"], meta["layout"], meta["heading"]) == (spec.course, spec.layout,
                                                                 spec.heading)
    assert meta["course_digest"] == course_digest(course)
    assert meta["options"] == json.loads(json.dumps(spec.plan_options().as_task(), default=str))
    thrust_max = dict(spec.options).get("thrust_max", traj.vehicle.thrust_max)
    check = check_reference(traj, course, thrust_max=thrust_max)
    assert check["passed"], check
    assert 0.0 <= check["min_rotor_thrust"] and check["max_rotor_thrust"] <= thrust_max
    if spec.heading == "fixed" and spec.course == "thesis-8.1" and not spec.options:
        assert traj.duration <= TABLE_8_2[(spec.layout, "fixed")]  # the thesis's fixed row
    # the cache hands out the shipped file for the same course and options, planning nothing
    monkeypatch.setenv("QUADRACE_CACHE", str(tmp_path / "cache"))
    assert cached_plan(course, spec.plan_options()).duration == traj.duration
    assert not (tmp_path / "cache").exists()


def _assert_same_trajectory(a, b, duration):
    t = np.linspace(0.0, duration, 3001)
    for x, y in zip(a.evaluate(t), b.evaluate(t), strict=True):
        np.testing.assert_array_equal(x, y)  # the same coefficients, the same arithmetic
    assert a.duration == b.duration


def test_reference_file_round_trip_is_exact(tmp_path):
    course = load_course("thesis-5.2-single-gate")
    r = plan(course, PlanOptions(n_values=8, samples=200, path_rounds=1))
    back = load_reference_file(save_reference(r.trajectory, tmp_path / "ref.npz"), course=course)
    _assert_same_trajectory(r.trajectory, back, r.lap_time)
    np.testing.assert_array_equal(back.gate_times, r.trajectory.gate_times)
    assert back.meta["course_digest"] == course_digest(course)  # written from the trajectory
    # a non-fixed heading (a shipped optimised-heading plan) and a direct-method plan (legs)
    c81 = load_course("thesis-8.1")
    opt = shipped_reference(c81, "standard", "optimised")
    again = load_reference_file(save_reference(opt, tmp_path / "opt.npz"), course=c81)
    _assert_same_trajectory(opt, again, opt.duration)
    from planners.spline_trajectory import SplineTrajectory

    knots = np.r_[np.zeros(6), 0.5, np.ones(6)]
    legs = SplineTrajectory(
        (BSpline(knots, np.linspace([0, 0, 0], [3, 1, -1], 7), 5),
         BSpline(knots, np.linspace([3, 1, -1], [6, 0, -1], 7), 5)), np.array([1.5, 2.0]),
        load_vehicle("cross"), yaw_angle=0.3, velocity_heading=False)
    back = load_reference_file(save_reference(legs, tmp_path / "legs.npz"))
    _assert_same_trajectory(legs, back, legs.duration)
    assert back.vehicle.layout.name == "cross"


def test_a_reference_file_keeps_its_vehicle_and_is_refused_on_another(tmp_path):
    from dataclasses import replace

    from planners.spline_trajectory import SplineTrajectory

    knots = np.r_[np.zeros(6), np.ones(6)]
    legs = SplineTrajectory((BSpline(knots, np.linspace([0, 0, 0], [3, 1, -1], 6), 5),),
                            np.array([2.0]), replace(load_vehicle("standard"), thrust_max=11.5))
    with pytest.raises(ValueError, match="shipped vehicle"):
        save_reference(legs, tmp_path / "x.npz")
    assert not (tmp_path / "x.npz").exists()


def test_shipped_references_go_only_to_their_own_options():
    c81 = load_course("thesis-8.1")
    assert shipped_reference(c81, "standard", "fixed") is not None
    assert shipped_reference(c81, "standard", "fixed", PlanOptions(thrust_max=11.5)) is not None
    assert shipped_reference(c81, "standard", "fixed", PlanOptions(thrust_max=11.0)) is None
    assert shipped_reference(c81, "standard", "fixed", PlanOptions(method="direct")) is None
    assert shipped_reference(c81, "cross", "fixed", PlanOptions(layout="standard")) is None
    assert shipped_reference(load_course("thesis-6.2"), "standard", "velocity") is None


def test_a_reference_for_another_course_is_refused(tmp_path):
    with pytest.raises(ValueError, match="planned for course"):
        load_reference_file(shipped_reference_path("thesis-8.1", "standard", "fixed"),
                            course=load_course("thesis-6.2"))
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="bad.npz: not a readable"):
        load_reference_file(bad)


def test_track_env_flies_the_shipped_reference_and_plans_other_courses(tmp_path, monkeypatch):
    monkeypatch.setenv("QUADRACE_CACHE", str(tmp_path / "cache"))
    env = gym.make("quadrace/Track-v0", course="thesis-8.1")
    shipped = shipped_reference(load_course("thesis-8.1"), "standard", "fixed")
    assert env.unwrapped.core.reference.duration == shipped.duration
    t = np.linspace(0.0, shipped.duration, 101)
    np.testing.assert_array_equal(env.unwrapped.core.reference.evaluate(t).pos,
                                  shipped.evaluate(t).pos)
    assert not (tmp_path / "cache").exists()  # nothing planned
    # a course with a shipped name but other content is planned, not given the shipped plan
    import tomllib

    shipped_toml = files("quadrace_env") / "data" / "courses" / "thesis-5.2-single-gate.toml"
    data = tomllib.loads(shipped_toml.read_text())
    assert shipped_reference(course_from_dict(data), "standard", "fixed") is not None
    data["gates"][0]["position"] = [5.0, 0.5, 0.0]
    assert shipped_reference(course_from_dict(data), "standard", "fixed") is None
