"""Entry points by name: the environment ids, and the planner that makes a course's reference.

String entry points only, as Gymnasium's registry: registering imports no environment module
(they sit in :mod:`quadrace_env.envs`, above the planners and controllers), and
:func:`planned_reference` imports the planner only when called, so the core, and the
controllers that fly a reference, import nothing above them.
"""

from __future__ import annotations

import importlib

from gymnasium.envs.registration import register, registry

__all__ = ["ENV_IDS", "REFERENCE_PLANNER", "TRACK_REFERENCE_DIGEST", "planned_reference",
           "register_envs"]

#: ``module:function`` that plans (or reads from the plan cache) a course's reference:
#: ``function(course, *, layout, heading, thrust_max) -> Trajectory``
REFERENCE_PLANNER = "planners.cache:plan_reference"

#: id -> (entry point, vector entry point)
ENV_IDS = {
    "quadrace/Race-v0": ("quadrace_env.envs.race:RaceEnv", "quadrace_env.envs.race:RaceVectorEnv"),
    "quadrace/Track-v0": ("quadrace_env.envs.track:TrackEnv",
                          "quadrace_env.envs.track:TrackVectorEnv"),
}


#: id -> the digest (:func:`planners.references.references_digest`) of the default references
#: that version flies: a Track env's task is its reference, so a new set is a new version
TRACK_REFERENCE_DIGEST = {
    "quadrace/Track-v0": "82d1129c4832cec65ade340e73e2772ee151535d90480ddfe02309f0ade0cc78",
}


def planned_reference(course, *, layout: str = "standard", heading: str = "fixed",
                      thrust_max: float | None = None):
    """The minimum-time reference of ``course`` (a name, file or Course), planned once.

    Through :data:`REFERENCE_PLANNER` (the plan cache of :mod:`planners`: a shipped course and
    options get the shipped reference). A failed plan raises the planner's error, a
    ``ValueError`` naming the gate, constraint or stage.
    """
    module, name = REFERENCE_PLANNER.split(":")
    return getattr(importlib.import_module(module), name)(course, layout=layout,
                                                           heading=heading,
                                                           thrust_max=thrust_max)


def register_envs() -> None:
    """Register every id once (idempotent)."""
    for env_id, (entry, vector_entry) in ENV_IDS.items():
        if env_id not in registry:
            register(id=env_id, entry_point=entry, vector_entry_point=vector_entry)
