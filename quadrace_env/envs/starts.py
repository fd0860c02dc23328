"""Race-v0's episode starts: the course start, a random gate, or a replayed gate passage.

Every start draws its offset from the member's own generator (uniform in a cube of half-side
``start_noise``). With probability ``random_start`` the episode starts instead just behind a
random gate (0.6-2 m past it on its axis, moving along it at up to ``start_speed``), facing the
next; with probability ``replay_start`` from a recorded state of a member that passed a gate
(:class:`ReplayBuffer`), so the later legs get as many states as the first. The draws, their
order and their number per member are fixed, so a seed gives the same start everywhere.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from quadrace_env.envs.kwargs import check_distance

__all__ = ["MAX_START_SPEED", "MAX_REPLAY_RECORDS", "RaceStarts", "ReplayBuffer"]

#: top speed of a random start (``start_speed``), m/s: a tenth of the velocity observations
#: bound, so that a start is inside the observation space
MAX_START_SPEED = 100.0
#: most replay-start records (``replay_capacity`` x gates; 256 x 5 by default): the buffers
#: are allocated when the environment is built, 208 bytes a record
MAX_REPLAY_RECORDS = 1_000_000


class ReplayBuffer:
    """Per gate, ring buffers of the packed states and previous actions of members just past it."""

    def __init__(self, n_gates: int, capacity: int, n_state: int):
        self.states = np.zeros((n_gates, capacity, n_state))
        self.actions = np.zeros((n_gates, capacity, 4))
        self.count = np.zeros(n_gates, dtype=np.int64)

    def record(self, members: np.ndarray, gate: np.ndarray, y: np.ndarray,
               prev_action: np.ndarray) -> None:
        """Store ``members``' rows of ``y`` and ``prev_action`` (each just past ``gate[i]``)."""
        cap = self.states.shape[1]
        for i in members:
            g = int(gate[i])
            slot = self.count[g] % cap
            self.states[g, slot] = y[i]
            self.actions[g, slot] = prev_action[i]
            self.count[g] += 1

    def draw(self, rng: np.random.Generator) -> tuple[int, int]:
        """A recorded ``(gate, slot)``: a gate with records, then one of its records."""
        filled = np.flatnonzero(self.count)
        g = int(filled[rng.integers(filled.size)])
        slot = int(rng.integers(min(self.count[g], self.states.shape[1])))
        return g, slot


@dataclass(frozen=True)
class RaceStarts:
    """How Race-v0's episodes start (its kwargs of the same names)."""

    start_noise: float = 0.1
    random_start: float = 0.0
    start_speed: float = 2.0
    replay_start: float = 0.0
    replay_capacity: int = 256

    def __post_init__(self) -> None:
        object.__setattr__(self, "start_noise", check_distance("start_noise", self.start_noise))
        p, q = float(self.random_start), float(self.replay_start)
        if not (np.isfinite(p) and 0.0 <= p <= 1.0):
            raise ValueError(f"random_start must be a probability in [0, 1] (got "
                             f"{self.random_start!r})")
        if not (np.isfinite(q) and 0.0 <= q <= 1.0 and p + q <= 1.0):
            raise ValueError("replay_start must be a probability in [0, 1] with random_start + "
                             f"replay_start <= 1 (got replay_start={self.replay_start!r}, "
                             f"random_start={self.random_start!r})")
        cap = self.replay_capacity
        if not (isinstance(cap, (int, np.integer)) and cap >= 1):
            raise ValueError(f"replay_capacity must be an integer >= 1 (got {cap!r})")
        speed = float(self.start_speed)
        if not (np.isfinite(speed) and 0 <= speed <= MAX_START_SPEED):
            raise ValueError(f"start_speed must be in [0, {MAX_START_SPEED:g}] m/s "
                             f"(MAX_START_SPEED; got {self.start_speed!r})")
        for name, value in (("random_start", p), ("replay_start", q), ("start_speed", speed),
                            ("replay_capacity", int(cap))):
            object.__setattr__(self, name, value)

    def check_course(self, n_gates: int, random_course: bool) -> None:
        """Refuse replay starts the course cannot hold (``ValueError`` naming the kwarg)."""
        if random_course and self.replay_start > 0:
            raise ValueError("replay_start needs a fixed course (its records are per gate); "
                             "with course='random' leave replay_start=0")
        if self.replay_capacity * n_gates > MAX_REPLAY_RECORDS:
            raise ValueError(f"replay_capacity={self.replay_capacity!r} records per gate x "
                             f"{n_gates} gates is above MAX_REPLAY_RECORDS = "
                             f"{MAX_REPLAY_RECORDS} (quadrace_env.envs.starts; each record is a "
                             "state and an action); give a smaller replay_capacity")

    def draw(self, rng: np.random.Generator, start: np.ndarray, n_gates: int,
             frames: Callable[[], tuple[np.ndarray, np.ndarray]], replay: ReplayBuffer
             ) -> tuple[np.ndarray, np.ndarray, float | None, int, tuple[int, int] | None]:
        """One member's start: ``(pos, vel, yaw or None, first gate, replayed record)``.

        ``start``: the course start's position; ``frames()``: the member's gate centres and
        rotations (``(G + 1, 3)``, ``(G + 1, 3, 3)``, the finish last). ``yaw`` is ``None``
        where the start faces the first gate as the course start does; a replayed record
        ``(gate, slot)`` replaces the whole state (and the previous action).
        """
        pos = start + rng.uniform(-1.0, 1.0, 3) * self.start_noise
        vel = np.zeros(3)
        if self.replay_start > 0 and replay.count.any():
            u = rng.random()
            if u < self.replay_start:
                g, slot = replay.draw(rng)
                return pos, vel, None, g + 1, (g, slot)
            take_random = u < self.replay_start + self.random_start
        else:
            take_random = self.random_start > 0 and rng.random() < self.random_start
        if not take_random:
            return pos, vel, None, 0, None
        gk = int(rng.integers(1, n_gates + 1))  # the gate (or finish) to fly to
        centres, rotations = frames()
        axis = rotations[gk - 1][:, 0]  # of the gate passed
        pos += centres[gk - 1] + axis * rng.uniform(0.6, 2.0) - start
        vel = axis * rng.uniform(0.0, self.start_speed)
        d = centres[gk] - pos
        return pos, vel, float(np.arctan2(d[1], d[0])), gk, None
