"""The seeded course generator of the planner suite and the envs (quadrace_env.random_course)."""

import tomllib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from quadrace_env.course import course_from_dict, course_to_toml, load_course
from quadrace_env.random_course import ALTITUDE_BAND, CLEARANCE, MAX_SLOPE, random_course


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), obstacles=st.integers(0, 3))
def test_random_courses_keep_the_flying_rules(seed, obstacles):
    c = random_course(seed, obstacles=obstacles)
    assert 4 <= len(c.gates) <= 10 and len(c.obstacles) == obstacles
    centres = np.array([g.position for g in c.gates])
    rim = c.gates[0].outer_radius
    gaps = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
    assert gaps[np.triu_indices(len(centres), 1)].min() >= 2 * rim + CLEARANCE - 1e-9
    height = -centres[:, 2]
    assert np.all((height >= ALTITUDE_BAND[0] - 1e-9) & (height <= ALTITUDE_BAND[1] + 1e-9))
    legs = np.diff(np.vstack([c.start.position, centres]), axis=0)
    rise = np.abs(legs[:, 2]) / np.linalg.norm(legs, axis=1)
    assert rise.max() <= MAX_SLOPE + 1e-9
    for sph in c.obstacles:
        assert np.linalg.norm(centres - sph.centre, axis=1).min() >= sph.radius + rim + CLEARANCE
        assert not sph.in_collision(c.start.position) and not sph.in_collision(c.finish.position)
    assert np.all(c.start.derivatives == 0.0)  # at rest
    assert np.all(np.isnan(c.finish.derivatives))


def test_the_same_seed_gives_the_same_course_and_the_toml_round_trips(tmp_path):
    a, b = random_course(7, obstacles=2), random_course(7, obstacles=2)
    assert course_to_toml(a) == course_to_toml(b)
    assert course_to_toml(random_course(8)) != course_to_toml(a)
    path = tmp_path / "c.toml"
    path.write_text(course_to_toml(a))
    back = load_course(path)
    np.testing.assert_array_equal(back.waypoints, a.waypoints)
    for g, h in zip(back.gates, a.gates, strict=True):
        np.testing.assert_array_equal(g.euler_deg, h.euler_deg)
    assert [o.radius for o in back.obstacles] == [o.radius for o in a.obstacles]
    # the NaN of a free derivative survives too
    thesis = load_course("thesis-6.2")
    again = course_from_dict(tomllib.loads(course_to_toml(thesis)))
    np.testing.assert_array_equal(again.finish.derivatives, thesis.finish.derivatives)


def test_a_gate_count_can_be_asked_for_and_obstacles_sit_across_a_leg():
    c = random_course(3, gates=6, obstacles=3)
    assert len(c.gates) == 6
    ends = np.vstack([c.start.position, [g.position for g in c.gates], c.finish.position])
    for sph in c.obstacles:  # each sphere cuts the straight line of some leg
        d = []
        for a, b in zip(ends[:-1], ends[1:], strict=True):
            u = np.clip((sph.centre - a) @ (b - a) / ((b - a) @ (b - a)), 0, 1)
            d.append(np.linalg.norm(sph.centre - (a + u * (b - a))))
        assert min(d) < sph.radius


@pytest.mark.parametrize("kw, pattern", [
    (dict(seed=-1), "seed must be an integer >= 0"),
    (dict(seed=1.5), "seed must be an integer"),
    (dict(seed=0, gates=0), "gates must be an integer"),
    (dict(seed=0, obstacles=-2), "obstacles must be an integer"),
    (dict(seed=0, hairpin_chance=2.0), "hairpin_chance must be in"),
    (dict(seed=0, max_tilt_deg=80.0), "max_tilt_deg must be in"),
    (dict(seed=0, gates=1000, attempts=2), "no course with 1000 gates"),
])
def test_bad_arguments_are_named(kw, pattern):
    with pytest.raises(ValueError, match=pattern):
        random_course(**kw)
