"""Race-v0's action modes: rotor thrusts, collective thrust and body rates, or acceleration.

Each mode turns the normalised action ``[-1, 1]^4`` into rotor-thrust commands: directly
(``rotor_thrusts``), through a body-rate loop (``ctbr``: collective and rates, the rate loop
cancelling the gyroscopic term), or through Lee's attitude loop (``acceleration``: an NED
acceleration and a yaw, made reachable first by :meth:`RaceActions.feasible`). The loops return
a function of the state, so the integrator re-evaluates them at every physics step.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from controllers.mixer import mix
from controllers.se3 import Reference, se3_wrench
from controllers.tracking import default_gains
from quadrace_env.dynamics import QuadState
from quadrace_env.envs.kwargs import check_choice, check_positive
from quadrace_env.vehicle import Vehicle

__all__ = ["ACTION_MODES", "ACCELERATION_CLIPS", "RaceActions"]

ACTION_MODES = ("rotor_thrusts", "ctbr", "acceleration")
#: how an acceleration command is made reachable (see RaceActions.feasible)
ACCELERATION_CLIPS = ("vertical_first", "direction")

#: a rotor-thrust command, or a function of the state giving one at each physics step
Command = np.ndarray | Callable[[QuadState], np.ndarray]


@dataclass(frozen=True, eq=False)
class RaceActions:
    """The action mode and its loop's settings (Race-v0's kwargs of the same names)."""

    vehicle: Vehicle
    action_mode: str = "rotor_thrusts"
    max_body_rate: float = 8.0
    rate_gain: float = 20.0
    max_accel: float = 6.0
    thrust_share: float = 0.95
    acceleration_clip: str = "vertical_first"
    attitude_gains: dict = field(default_factory=default_gains)

    def __post_init__(self) -> None:
        check_choice("action_mode", self.action_mode, ACTION_MODES)
        for name in ("max_body_rate", "rate_gain", "max_accel"):
            object.__setattr__(self, name, check_positive(name, getattr(self, name)))
        share = float(self.thrust_share)
        if not (np.isfinite(share) and 0.0 < share <= 1.0):
            raise ValueError(f"thrust_share must be in (0, 1] (got {self.thrust_share!r})")
        object.__setattr__(self, "thrust_share", share)
        check_choice("acceleration_clip", self.acceleration_clip, ACCELERATION_CLIPS)
        hover_share = self.vehicle.hover_thrust / self.vehicle.thrust_max
        if self.acceleration_clip == "direction" and share <= hover_share:
            raise ValueError(f"thrust_share={self.thrust_share!r} cannot hold hover (the vehicle "
                             f"needs {hover_share:.3f} of its thrust); acceleration_clip="
                             "'direction' scales commands about hover: raise thrust_share")

    def command(self, actions: np.ndarray, thrust_max: np.ndarray,
                record: Callable[[np.ndarray], None]) -> Command:
        """The rotor-thrust command of normalised ``actions`` ``(N, 4)``.

        ``thrust_max``: each member's rotor limit (N, domain randomisation); ``record`` is
        given every thrust command the loops produce (the env keeps the last one).
        """
        if self.action_mode == "rotor_thrusts":
            cmd = 0.5 * (actions + 1.0) * self.vehicle.thrust_max
            record(np.minimum(cmd, thrust_max[:, None]))
            return cmd
        if self.action_mode == "ctbr":
            return self._rate_loop(actions, record)
        return self._attitude_loop(actions, record)

    def _rate_loop(self, actions: np.ndarray, record) -> Command:
        v = self.vehicle
        collective = (actions[:, 0] + 1.0) * 2.0 * v.thrust_max
        w_cmd = actions[:, 1:] * self.max_body_rate

        def thrusts(state: QuadState) -> np.ndarray:
            w = state.omega
            jw = w @ v.inertia.T
            moment = (self.rate_gain * (w_cmd - w)) @ v.inertia.T + np.cross(w, jw)
            out, _ = mix(np.concatenate([collective[:, None], moment], axis=1), vehicle=v)
            record(out)
            return out

        return thrusts

    def _attitude_loop(self, actions: np.ndarray, record) -> Command:
        v = self.vehicle
        acc = self.feasible(actions[:, :3] * self.max_accel)
        yaw = actions[:, 3] * np.pi
        zeros = np.zeros_like(acc)

        def thrusts(state: QuadState) -> np.ndarray:
            # zero position/velocity error: Lee's law reduces to the acceleration command
            ref = Reference(state.pos, state.vel, acc, yaw, zeros, zeros)
            wrench, _ = se3_wrench(state, ref, vehicle=v, gains=self.attitude_gains)
            out, _ = mix(wrench, vehicle=v)
            record(out)
            return out

        return thrusts

    def feasible(self, acc: np.ndarray) -> np.ndarray:
        """``acc`` (``(N, 3)``, NED) with its thrust ``m (a - g e3)`` inside ``thrust_share``.

        ``F = thrust_share x`` the nominal vehicle's four-rotor limit (like the attitude loop,
        it knows only the nominal model under domain randomisation). Both rules leave a
        reachable command unchanged and never cost height a command did not ask to lose (the
        vehicle hovers at 89 % of its thrust: a saturated tilt would fall):

        * ``acceleration_clip="vertical_first"``: the vertical force is clipped to
          ``[0, F]``, then the horizontal part scaled to fit ``|f| <= F``. A full climb
          leaves no horizontal force at all.
        * ``"direction"``: the command keeps its direction from hover and is shortened to the
          boundary, ``a = s a_d`` with the largest ``s <= 1`` for which ``|m (s a_d - g e3)|
          <= F`` (hover lies inside, so ``s`` is the positive root of a quadratic), and the
          thrust may not pull down (``s a_z <= g``). Climb and horizontal command share what is
          left in proportion, so every component of the command keeps a say.
        """
        m, g = self.vehicle.mass, self.vehicle.gravity
        cap = self.thrust_share * 4.0 * self.vehicle.thrust_max
        if self.acceleration_clip == "direction":
            # |s a - g e3|^2 = (F/m)^2:  s^2 |a|^2 - 2 s g a_z + g^2 - (F/m)^2 = 0
            aa = np.einsum("ni,ni->n", acc, acc)
            b = g * acc[:, 2]
            c = (cap / m) ** 2 - g ** 2  # > 0 (hover reachable), checked in __post_init__
            root = (b + np.sqrt(b * b + aa * c)) / np.maximum(aa, 1e-300)
            s = np.minimum(1.0, root)
            pull = acc[:, 2] > g  # more than free fall asked: the thrust cannot pull down
            s[pull] = np.minimum(s[pull], g / acc[pull, 2])
            return acc * s[:, None]
        fz = np.clip(m * (acc[:, 2] - g), -cap, 0.0)
        fh = m * acc[:, :2]
        room = np.sqrt(np.maximum(cap ** 2 - fz ** 2, 0.0))
        planar = np.linalg.norm(fh, axis=-1)
        scale = np.where(planar > room, room / np.maximum(planar, 1e-12), 1.0)
        out = np.empty_like(acc)
        out[:, :2] = fh * scale[:, None] / m
        out[:, 2] = fz / m + g
        return out
