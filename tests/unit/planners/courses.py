"""Small courses shared by the planners' tests."""

import numpy as np

from planners.wsa import select_waypoints

DENSE = np.linspace(0.0, 1.0, 20001)


def sphere_course(centre, radius=0.6):
    """Two gates on a line from a start at rest, and a sphere of ``radius`` at ``centre``."""
    from quadrace_env.course import Boundary, Course, Gate, Sphere

    rest = np.zeros((4, 3))
    gates = (Gate(np.array([5.0, 0.0, -2.0])), Gate(np.array([14.0, 0.0, -2.0])))
    return Course("sphere", Boundary(np.zeros(3), rest), Boundary(np.array([18.0, 0.0, -2.0])),
                  gates=gates, obstacles=(Sphere(np.asarray(centre, float), radius),))


def on_the_path(kind="piecewise"):
    """A point of the WSA's path between the two gates when no sphere is in the way."""
    pts = select_waypoints(sphere_course([9.5, 30.0, -2.0]), kind=kind).path(DENSE)
    return pts[np.argmin(np.abs(pts[:, 0] - 9.5))] + [0.0, 0.1, 0.0]
