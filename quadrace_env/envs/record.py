"""A Gymnasium wrapper that records each episode's flown states as a flight log ``.npz``."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np

from quadrace_env.flightlog import save_flight_log

__all__ = ["RecordFlight"]


class RecordFlight(gym.Wrapper):
    """Record the true state, rotor commands (and Track-v0's reference) at every step.

    As in :class:`quadrace_env.simulate.SimLog`, row ``k`` holds the state at ``t_k`` and the
    rotor command applied from ``t_k`` to ``t_{k+1}`` (the last row repeats the last command).

    When an episode ends (or on ``close``) the log is written atomically to
    ``folder/episode_{k:04d}.npz`` in the format of :mod:`quadrace_env.flightlog`, which
    ``python -m planners animate`` plays back. Works with this package's environments.

    Args:
        env: a ``quadrace/Race-v0`` or ``quadrace/Track-v0`` environment.
        folder: output folder (created).
    """

    def __init__(self, env: gym.Env, folder: str | Path):
        super().__init__(env)
        self.folder = Path(folder)
        self.episode = 0
        self.paths: list[Path] = []
        self._rows: list[tuple] = []
        self._commands: list[np.ndarray] = []

    def _record(self) -> None:
        core = self.env.unwrapped.core
        s = self.env.unwrapped.state
        ref = None
        if hasattr(core, "points"):
            k = min(int(core.sim.steps[0]), core.n_ref)
            ref = core.points.pos[k].copy()
        self._rows.append((float(core.sim.time[0]), s.pos, s.vel, s.rot, s.omega, ref))

    def reset(self, **kwargs):
        """Start recording a new episode (a recorded, unfinished one is written first)."""
        self._flush()
        out = self.env.reset(**kwargs)
        self._record()
        return out

    def step(self, action):
        """Step and record; the log is written when the episode ends."""
        out = self.env.step(action)
        self._commands.append(np.array(self.env.unwrapped.core.last_thrusts[0], dtype=float))
        self._record()
        if out[2] or out[3]:
            self._flush()
        return out

    def _flush(self) -> None:
        if len(self._rows) < 2:
            self._rows, self._commands = [], []
            return
        cols = list(zip(*self._rows, strict=True))
        core = self.env.unwrapped.core
        refs = None if cols[5][0] is None else np.array(cols[5])
        commands = np.array(self._commands + self._commands[-1:])
        path = self.folder / f"episode_{self.episode:04d}.npz"
        save_flight_log(path, t=np.array(cols[0]), pos=np.array(cols[1]), vel=np.array(cols[2]),
                        rot=np.array(cols[3]), omega=np.array(cols[4]), thrusts=commands,
                        ref_pos=refs, meta={"source": self.env.spec.id if self.env.spec else "env",
                                            "course": core.course.name,
                                            "layout": core.vehicle.layout.name})
        self.paths.append(path)
        self.episode += 1
        self._rows, self._commands = [], []

    def close(self):
        """Write any unfinished episode, then close."""
        self._flush()
        super().close()
