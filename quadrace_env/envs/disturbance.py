"""The environments' disturbance kwarg: its values and the per-member disturbance it names.

The physics the environments step is the core's :class:`~quadrace_env.batched_sim.BatchedSim`.
"""

from __future__ import annotations

from quadrace_env.disturbances import make_disturbance
from quadrace_env.envs.kwargs import check_choice

__all__ = ["ENV_DISTURBANCES", "make_env_disturbance"]

#: the ``disturbance`` kwarg's values
ENV_DISTURBANCES = ("none", "square", "sine", "wind")


def make_env_disturbance(name: str, *, wind_speed: float, speed_range=None,
                         params: dict | None = None):
    """The disturbance of the ``disturbance`` kwarg (``none``, ``square``, ``sine``, ``wind``).

    :func:`~quadrace_env.disturbances.make_disturbance` with a wind per member; a bad
    ``disturbance_kwargs`` raises a ``ValueError`` naming the kwarg.
    """
    check_choice("disturbance", name, ENV_DISTURBANCES)
    params = dict(params or {})
    try:
        return make_disturbance(name, wind_speed=wind_speed, per_member=True,
                                speed_range=speed_range, **params)
    except (TypeError, ValueError) as exc:  # an unknown key, or a value float() refuses
        raise ValueError(f"disturbance_kwargs {params} do not fit disturbance={name!r}: "
                         f"{exc}") from None
