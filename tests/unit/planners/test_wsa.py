import numpy as np
import pytest

from planners.errors import PlannerError
from planners.wsa import centre_waypoints, select_waypoints, simple_waypoints
from quadrace_env.course import load_course
from tests.unit.planners.courses import DENSE, on_the_path, sphere_course


def check_free_and_passed(course, ws):
    pts = ws.path(DENSE)
    assert not course.gate_collisions(pts).any()
    assert course.passages(pts).count == len(course.gates)


@pytest.mark.parametrize("name", ["thesis-5.2-single-gate", "thesis-5.2-three-gates",
                                  "thesis-6.2", "thesis-8.1"])
@pytest.mark.parametrize("kind", ["polynomial", "piecewise"])
def test_wsa_collision_free_on_thesis_courses(name, kind):
    course = load_course(name)
    ws = select_waypoints(course, kind=kind)
    assert ws.collision_free
    check_free_and_passed(course, ws)
    # waypoints are start, gates in order (with corrections), finish
    assert ws.kinds[0] == "start" and ws.kinds[-1] == "finish"
    assert list(ws.gate_index[np.array([k == "gate" for k in ws.kinds])]) == list(
        range(len(course.gates)))
    np.testing.assert_allclose(ws.path(ws.path.tau), ws.positions, atol=1e-8)


def test_single_gate_needs_entry_and_exit():
    course = load_course("thesis-5.2-single-gate")
    assert not centre_waypoints(course).collision_free  # first iteration collides (Fig. 5.4a)
    ws = select_waypoints(course)
    assert ws.kinds == ("start", "entry", "gate", "exit", "finish")
    assert ws.iterations <= 6  # thesis: four iterations


def test_simple_approach_collision_free_on_three_gates():
    course = load_course("thesis-5.2-three-gates")
    ws = simple_waypoints(course)
    assert ws.collision_free
    check_free_and_passed(course, ws)
    # entry/exit points on each gate axis at one gate length
    g = course.gates[1]
    np.testing.assert_allclose(ws.positions[4], g.position - g.length * g.axis)


def test_wsa_limit_names_the_gate():
    course = load_course("thesis-5.2-single-gate")
    with pytest.raises(PlannerError, match="gate 0") as info:
        select_waypoints(course, max_offset=0.5)
    assert info.value.status == "wsa_limit" and info.value.gate == 0


def test_wsa_goes_round_a_sphere_on_the_line_between_gates():
    course = sphere_course(on_the_path())
    assert not centre_waypoints(course, kind="piecewise").collision_free  # the path hits it
    ws = select_waypoints(course, kind="piecewise")
    assert ws.collision_free and "obstacle" in ws.kinds
    pts = ws.path(DENSE)
    assert not course.in_collision(pts).any()
    assert course.passages(pts).count == 2


@pytest.mark.parametrize("centre, what", [([5.0, 0.2, -2.0], "gate 0's opening"),
                                          ([0.1, 0.0, 0.0], "the start"),
                                          ([18.0, 0.0, -2.3], "the finish")])
def test_an_unavoidable_sphere_is_named(centre, what):
    with pytest.raises(PlannerError, match=f"obstacle 0 .* covers {what}") as info:
        select_waypoints(sphere_course(centre))
    assert info.value.status == "obstacle"
