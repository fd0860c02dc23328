"""The path stage's clearance rows: the ring's signed distance, exact derivatives, cut rounds."""

from dataclasses import replace

import numpy as np
import pytest

from planners.clearance import GATE_MARGIN, Clearance, ring_distance
from planners.virtual import solve_path
from planners.wsa import select_waypoints
from quadrace_env.course import Sphere, load_course

SIZE = np.array([0.25, 0.35, 1.0])  # half length, inner and outer radius


def test_ring_distance_closed_forms():
    q = np.array([[0.0, 0.2, 0.0],    # in the opening: 0.15 to the inner face
                  [1.0, 0.0, 0.5],    # beside the slab: 0.75 to its face
                  [0.0, 0.0, 1.3],    # outside the outer radius: 0.3
                  [0.55, 1.4, 0.0],   # beyond a corner: hypot(0.3, 0.4)
                  [0.0, 0.5, 0.0]])   # inside the ring: minus the depth, 0.15 to the opening
    dist, _ = ring_distance(q, SIZE)
    np.testing.assert_allclose(dist, [0.15, 0.75, 0.3, 0.5, -0.15], atol=1e-5)


def test_ring_distance_gradient_matches_central_differences():
    rng = np.random.default_rng(3)
    q = rng.uniform(-1.5, 1.5, (200, 3))
    _, grad = ring_distance(q, SIZE)
    h = 1e-6
    fd = np.stack([(ring_distance(q + h * e, SIZE)[0] - ring_distance(q - h * e, SIZE)[0])
                   / (2 * h) for e in np.eye(3)], axis=1)
    np.testing.assert_allclose(grad, fd, atol=1e-5)


@pytest.fixture(scope="module")
def start():
    course = load_course("thesis-8.1")
    return course, select_waypoints(course, kind="piecewise").path


def test_the_start_meets_its_rows_and_their_jacobian_is_exact(start):
    course, path = start
    rows = Clearance.around(path, course)
    assert len(rows) > 0 and rows.ring.all()
    assert rows.rows(path).min() >= 0.0
    jac = rows.jacobian(path)
    h = 1e-6
    fd = []
    for j in range(1, len(path.tau) - 1):
        moved = []
        for k in (-1, 1):
            tau = path.tau.copy()
            tau[j] += k * h
            moved.append(rows.rows(solve_path(path.waypoints, tau, path.start, path.end,
                                              kind="piecewise")))
        fd.append((moved[1] - moved[0]) / (2 * h))
    fd = np.array(fd).T
    np.testing.assert_allclose(jac, fd, rtol=0, atol=1e-5 * np.abs(fd).max())


def test_a_cut_adds_violated_rows_where_the_path_enters_a_sphere(start):
    course, path = start
    centre = path(np.array([0.3]))[0]
    blocked = replace(course, obstacles=(Sphere(centre, 0.4),))
    rows = Clearance.around(path, course)
    cut = rows.cut(path, blocked)
    assert len(cut) > len(rows)
    new = cut.rows(path)[len(rows):]
    assert (new < 0).all()  # inside: the distance there is short of the margin
    assert new.min() == pytest.approx(-(0.4 + GATE_MARGIN) ** 2, abs=0.05)
