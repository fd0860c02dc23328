"""Random planar waypoint sets for the Monte Carlo studies (thesis 5.3.4, 6.2.4).

Each set starts at the origin; consecutive waypoints are ``3 < dW < 5`` m apart and the turn
angle between consecutive legs is within ``+-max_turn`` (Figure 5.13). All randomness comes from
the ``np.random.Generator`` passed in.
"""

from __future__ import annotations

import numpy as np

__all__ = ["random_planar_waypoints"]


def random_planar_waypoints(
    rng: np.random.Generator,
    *,
    n_min: int = 5,
    n_max: int = 10,
    d_min: float = 3.0,
    d_max: float = 5.0,
    max_turn: float = np.pi / 2,
) -> np.ndarray:
    """``(W, 3)`` waypoints with ``n_min <= W <= n_max`` in the ``e1-e2`` plane (x3 = 0)."""
    if not (2 <= n_min <= n_max):
        raise ValueError(f"need 2 <= n_min <= n_max (got {n_min}, {n_max})")
    if not (0 < d_min <= d_max):
        raise ValueError(f"need 0 < d_min <= d_max (got {d_min}, {d_max})")
    n = int(rng.integers(n_min, n_max + 1))
    pts = [np.zeros(3)]
    heading = rng.uniform(-np.pi, np.pi)
    for i in range(n - 1):
        if i:
            heading += rng.uniform(-max_turn, max_turn)
        d = rng.uniform(d_min, d_max)
        pts.append(pts[-1] + d * np.array([np.cos(heading), np.sin(heading), 0.0]))
    return np.array(pts)
