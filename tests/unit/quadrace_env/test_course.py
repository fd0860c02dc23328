import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from quadrace_env.course import (
    CourseError,
    Gate,
    Sphere,
    available_courses,
    collision_region_from_hoop,
    load_course,
)
from quadrace_env.rotations import euler_to_matrix, matrix_to_euler
from quadrace_env.vehicle import load_vehicle

GOOD = """
name = "t"
[start]
position = [0.0, 0.0, 0.0]
[finish]
position = [10.0, 0.0, 0.0]
[[gates]]
position = [3.0, 0.0, 0.0]
inner_radius = 0.5
outer_radius = 1.0
length = 0.4
[[gates]]
position = [6.0, 0.0, 0.0]
euler_deg = [0.0, 0.0, 0.0]
inner_radius = 0.5
outer_radius = 1.0
length = 0.4
"""


def test_single_gate_matrix_of_5_2_2():
    # R_h printed in 5.2.2 for euler_deg = [0, 30, 90] (its "0.8666" is a typo of 0.866)
    gate = load_course("thesis-5.2-single-gate").gates[0]
    expected = np.array([[0, -1, 0], [0.866, 0, 0.5], [-0.5, 0, 0.866]])
    np.testing.assert_allclose(gate.rotation, expected, atol=3e-4)
    np.testing.assert_allclose(gate.rotation, euler_to_matrix(np.deg2rad([0, 30, 90])))


@given(st.lists(st.floats(-80, 80), min_size=3, max_size=3))
@settings(max_examples=50, deadline=None)
def test_euler_round_trip(deg):
    ang = np.deg2rad(deg)
    np.testing.assert_allclose(matrix_to_euler(euler_to_matrix(ang)), ang, atol=1e-10)


def test_euler_is_rz_ry_rx():
    a, b, c = 0.3, -0.4, 1.1
    rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    rz = np.array([[np.cos(c), -np.sin(c), 0], [np.sin(c), np.cos(c), 0], [0, 0, 1]])
    np.testing.assert_allclose(euler_to_matrix([a, b, c]), rz @ ry @ rx, atol=1e-15)


def test_shipped_courses():
    assert set(available_courses()) >= {
        "thesis-5.2-single-gate", "thesis-5.2-three-gates", "thesis-6.2", "thesis-8.1"}
    c81 = load_course("thesis-8.1")
    assert len(c81.gates) == 5
    np.testing.assert_array_equal(c81.gates[3].position, [20, 8, -6])
    np.testing.assert_array_equal(c81.finish.position, [0, 2, -1])
    np.testing.assert_array_equal(c81.start.conditions(), np.zeros((5, 3)))
    assert np.all(np.isnan(c81.finish.derivatives))
    c62 = load_course("thesis-6.2")
    np.testing.assert_array_equal(c62.start.velocity, [4.0, -0.8, 0.0])
    assert c62.finish.velocity[0] == 0 and np.isnan(c62.finish.velocity[2])
    assert [g.inner_radius for g in c62.gates] == [0.6] * 3
    c3 = load_course("thesis-5.2-three-gates")
    np.testing.assert_array_equal(c3.gates[2].euler_deg, [0, -10, -160])
    assert c3.waypoints.shape == (5, 3)


def test_collision_region():
    g = Gate(np.array([1.0, 2.0, -1.0]), np.array([0, 0, 90.0]), inner_radius=0.5,
             outer_radius=1.0, length=0.4)
    axis = g.axis
    np.testing.assert_allclose(axis, [0, 1, 0], atol=1e-15)
    side = np.array([1.0, 0.0, 0.0])  # perpendicular to the axis
    pts = np.array([
        g.position,                          # centre: free
        g.position + 0.75 * side,            # in the annulus: collision
        g.position + 0.75 * side + 0.19 * axis,  # still within length/2
        g.position + 0.75 * side + 0.21 * axis,  # beyond length/2: free
        g.position + 1.01 * side,            # outside the outer radius: free
        g.position + 0.49 * side,            # inside the opening: free
    ])
    np.testing.assert_array_equal(g.in_collision(pts), [False, True, True, False, False, False])
    batched = g.in_collision(np.broadcast_to(pts, (4, 6, 3)))
    assert batched.shape == (4, 6) and batched.sum() == 8


def test_passage():
    g = Gate(np.zeros(3), np.zeros(3), inner_radius=0.5, outer_radius=1.0, length=0.4)
    p0 = np.array([[-1, 0, 0], [1, 0, 0], [-1, 0.7, 0], [-1, 0.3, 0.3], [-1, 2, 0], [-1, 0, 0]])
    p1 = np.array([[1, 0, 0], [-1, 0, 0], [1, 0.7, 0], [1, 0.3, 0.3], [1, 2, 0], [-0.5, 0, 0]])
    np.testing.assert_array_equal(g.passage(p0, p1), [True, False, False, True, False, False])


def test_passages_in_order():
    c = load_course("thesis-8.1")
    path = np.vstack([c.start.position] + [
        np.vstack([g.position - 0.1 * g.axis, g.position + 0.1 * g.axis]) for g in c.gates
    ] + [c.finish.position])
    res = c.passages(path)
    assert res.count == 5 and res.segments == [1, 3, 5, 7, 9]
    # skipping gate 2 stops the count at 1, even though later gates are passed
    skip = np.delete(path, [3, 4], axis=0)
    assert c.passages(skip).count == 1


def test_clearance_eq_2_11():
    v = load_vehicle("standard")
    inner, outer, length = collision_region_from_hoop(1.5, 0.1, d_max=v.d_max, margin=0.05)
    clear = v.d_max + 0.05
    assert inner == pytest.approx(1.5 - 0.05 - clear)
    assert outer == pytest.approx(1.5 + 0.05 + clear)
    assert length == pytest.approx(2 * clear + 0.1)
    g = Gate.from_hoop(np.zeros(3), np.zeros(3), hoop_radius=1.5, hoop_thickness=0.1,
                       d_max=v.d_max)
    assert g.inner_radius == pytest.approx(1.45 - v.d_max)
    with pytest.raises(ValueError, match="too small"):
        collision_region_from_hoop(0.4, 0.1, d_max=v.d_max)


def test_sphere_and_course_collision():
    s = Sphere(np.array([0, 0, -1.0]), 0.5)
    np.testing.assert_array_equal(s.in_collision(np.array([[0, 0, -1.2], [0, 0, 0]])),
                                  [True, False])
    with pytest.raises(ValueError, match="radius"):
        Sphere(np.zeros(3), -1.0)


def test_obstacles_in_file(tmp_path):
    f = tmp_path / "obs.toml"
    f.write_text(GOOD + "[[obstacles]]\ncentre = [8.0, 0.0, 0.0]\nradius = 0.5\n")
    c = load_course(f)
    assert len(c.obstacles) == 1
    hits = c.in_collision(np.array([[8.0, 0.2, 0.0], [3.0, 0.7, 0.0], [5.0, 0, 0]]))
    np.testing.assert_array_equal(hits, [True, True, False])
    assert c.obstacle_collisions(np.zeros((2, 3))).shape == (2, 1)


@pytest.mark.parametrize(
    ("old", "new", "pattern"),
    [
        ('inner_radius = 0.5\nouter_radius = 1.0\nlength = 0.4\n[[gates]]',
         'outer_radius = 1.0\nlength = 0.4\n[[gates]]', r"gates\[0\]\.inner_radius: missing"),
        ('position = [6.0, 0.0, 0.0]', 'position = [6.0, 0.0]', r"gates\[1\]\.position.*3 entries"),
        ('position = [6.0, 0.0, 0.0]', 'position = [6.0, nan, 0.0]', r"gates\[1\]\.position.*finite"),
        ('euler_deg = [0.0, 0.0, 0.0]\ninner_radius = 0.5', 'euler_deg = [0.0, 0.0, 0.0]\ninner_radius = 1.5',
         r"gates\[1\].*inner_radius.*smaller than outer_radius"),
        ('length = 0.4\n[[gates]]', 'length = -0.4\n[[gates]]', r"gates\[0\]\.length.*> 0"),
        ('euler_deg = [0.0, 0.0, 0.0]', 'euler = [0.0, 0.0, 0.0]', r"gates\[1\]: unknown key.*euler"),
        ('[finish]\nposition = [10.0, 0.0, 0.0]', '', r"missing \[finish\]"),
        ('[start]\nposition = [0.0, 0.0, 0.0]', '[start]\nvelocity = [0.0, 0.0, 0.0]',
         r"start\.position: missing"),
        ('name = "t"', 'name = "t"\nlaps = 3', r"unknown key.*laps"),
        ('name = "t"', 'name = "t', r"not valid TOML"),
    ],
)
def test_malformed_course_errors_name_file_gate_field(tmp_path, old, new, pattern):
    assert old in GOOD
    f = tmp_path / "bad.toml"
    f.write_text(GOOD.replace(old, new, 1))
    with pytest.raises(CourseError, match=pattern) as info:
        load_course(f)
    assert "bad.toml" in str(info.value)


def test_nan_derivative_means_free(tmp_path):
    f = tmp_path / "ok.toml"
    f.write_text(GOOD.replace('[finish]\nposition = [10.0, 0.0, 0.0]',
                              '[finish]\nposition = [10.0, 0.0, 0.0]\nvelocity = [0.0, nan, 0.0]'))
    c = load_course(f)
    assert c.finish.velocity[0] == 0 and np.isnan(c.finish.velocity[1])


def test_unknown_course_lists_shipped():
    with pytest.raises(CourseError, match="thesis-8.1"):
        load_course("thesis-9.9")
    with pytest.raises(CourseError, match="does not exist"):
        load_course("missing/file.toml")
