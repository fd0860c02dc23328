"""The tasks' observations: their layouts, bounds and the compiled Race-v0 observation.

A layout is ``(name, size)`` pairs in order (:func:`quadrace_env.state.layout_slices` gives
their slices); error messages about a bad observation name the fields. Race-v0 observes the
vehicle in the frame of its next gate and the two gates after it (:func:`race_observation`,
compiled: in numpy, with its ``(N, 3, 3)`` gathers, it was most of a large batch's step time);
Track-v0 its tracking errors, the reference's feed-forward and the base controller's command
(:func:`assemble`). Neither depends on the course's size, so every course shares the spaces.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from quadrace_env.kernels import BatchKernel
from quadrace_env.state import OMEGA0, POS0, ROT0, VEL0, layout_slices

__all__ = ["RACE_OBSERVATION", "RACE_OBSERVATION_BOUND", "TRACK_OBSERVATION",
           "TRACK_OBSERVATION_BOUND", "TRACK_CLIP", "race_observation", "assemble"]

#: observation layout: (name, size); see the RaceEnv docstring for frames and units
RACE_OBSERVATION = (
    ("position_in_gate", 3),
    ("velocity_in_gate", 3),
    ("attitude_in_gate", 6),
    ("body_rates", 3),
    ("gate1_position", 3),
    ("gate1_attitude", 6),
    ("gate2_position", 3),
    ("gate2_attitude", 6),
    ("previous_action", 4),
)
RACE_DIM = sum(n for _, n in RACE_OBSERVATION)
# bounds: positions within the divergence bound (1e4 m), speeds and rates (1e3), unit entries
RACE_OBSERVATION_BOUND = np.concatenate([
    np.full(3, 1e4), np.full(3, 1e3), np.ones(6), np.full(3, 1e3), np.full(3, 1e4), np.ones(6),
    np.full(3, 1e4), np.ones(6), np.ones(4)]).astype(np.float32)


@njit(cache=True, inline="always")
def _observe_member(b, y, gate, centres, rotations, prev_action, n_gates, out
                    ):  # pragma: no cover - compiled
    """Fill row ``b`` of ``out`` (``(N, 37)``) as the RaceEnv docstring's table."""
    g = gate[b]
    rg = rotations[g]
    for i in range(3):  # R_g^T (x - c), R_g^T v
        out[b, i] = (rg[0, i] * (y[b, POS0] - centres[g, 0])
                     + rg[1, i] * (y[b, POS0 + 1] - centres[g, 1])
                     + rg[2, i] * (y[b, POS0 + 2] - centres[g, 2]))
        out[b, 3 + i] = (rg[0, i] * y[b, VEL0] + rg[1, i] * y[b, VEL0 + 1]
                         + rg[2, i] * y[b, VEL0 + 2])
    for c in range(2):  # columns 0, 1 of R_g^T R (R row-major: R[i, j] at ROT0 + 3 i + j)
        for i in range(3):
            out[b, 6 + 3 * c + i] = (rg[0, i] * y[b, ROT0 + c] + rg[1, i] * y[b, ROT0 + 3 + c]
                                     + rg[2, i] * y[b, ROT0 + 6 + c])
    for i in range(3):
        out[b, 12 + i] = y[b, OMEGA0 + i]
    col = 15
    for k in (1, 2):
        gk = min(g + k, n_gates)
        for i in range(3):
            out[b, col + i] = (rg[0, i] * (centres[gk, 0] - centres[g, 0])
                               + rg[1, i] * (centres[gk, 1] - centres[g, 1])
                               + rg[2, i] * (centres[gk, 2] - centres[g, 2]))
        rk = rotations[gk]
        for c in range(2):
            for i in range(3):
                out[b, col + 3 + 3 * c + i] = (rg[0, i] * rk[0, c] + rg[1, i] * rk[1, c]
                                               + rg[2, i] * rk[2, c])
        col += 9
    for i in range(4):
        out[b, 33 + i] = prev_action[b, i]


# serial and threaded variants, picked by batch size (quadrace_env.kernels)
@njit(cache=True)
def _race_observation_serial(y, gate, centres, rotations, prev_action, n_gates, out
                             ):  # pragma: no cover - compiled
    for b in range(y.shape[0]):
        _observe_member(b, y, gate, centres, rotations, prev_action, n_gates, out)


@njit(cache=True, parallel=True)
def _race_observation_parallel(y, gate, centres, rotations, prev_action, n_gates, out
                               ):  # pragma: no cover - compiled
    for b in prange(y.shape[0]):
        _observe_member(b, y, gate, centres, rotations, prev_action, n_gates, out)


_OBSERVATION = BatchKernel("race.observe", _race_observation_serial, _race_observation_parallel)


def race_observation(y: np.ndarray, gate: np.ndarray, prev_action: np.ndarray,
                     centres: np.ndarray, rotations: np.ndarray, n_gates: int) -> np.ndarray:
    """``(N, 37)`` float32 Race-v0 observations of packed states ``y`` on one course."""
    obs = np.empty((y.shape[0], RACE_DIM), dtype=np.float32)
    _OBSERVATION.select(y.shape[0])(np.ascontiguousarray(y), gate, centres, rotations,
                                    np.ascontiguousarray(prev_action), n_gates, obs)
    return obs


TRACK_OBSERVATION = (
    ("position_error", 3),
    ("velocity_error", 3),
    ("attitude_error", 3),
    ("rate_error", 3),
    ("reference_acceleration", 3),
    ("reference_body_rates", 3),
    ("base_command", 4),
    ("disturbance_estimate", 3),
    ("previous_action", 4),
)
TRACK_DIM = sum(n for _, n in TRACK_OBSERVATION)
#: bound of Track-v0's unbounded entries (the base command is clipped to it in the observation)
TRACK_CLIP = 1e6
#: Track-v0's bounds: errors within the divergence bounds, unit attitude errors and actions
TRACK_OBSERVATION_BOUND = np.concatenate([
    np.full(3, 1e4), np.full(3, 2e3), np.ones(3), np.full(3, 2e3), np.full(6, 1e4),
    np.full(4, TRACK_CLIP), np.full(3, TRACK_CLIP), np.ones(4)]).astype(np.float32)


def assemble(layout: tuple[tuple[str, int], ...], parts) -> np.ndarray:
    """``(N, dim)`` float32 observations: ``parts`` (one ``(N, size)`` array per field) in order."""
    fields = layout_slices(layout)
    obs = np.empty((len(parts[0]), sum(n for _, n in layout)), dtype=np.float32)
    for sl, part in zip(fields.values(), parts, strict=True):
        obs[:, sl] = part  # rounded to float32 as it is written
    return obs
