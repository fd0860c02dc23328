"""Registration of the environment ids with Gymnasium (called on ``import quadrace_env``).

String entry points only: registering imports no environment module (they sit in
:mod:`quadrace_env.envs`, above the planners and controllers), so the core stays below them.
"""

from __future__ import annotations

from gymnasium.envs.registration import register, registry

__all__ = ["ENV_IDS", "TRACK_REFERENCE_DIGEST", "register_envs"]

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


def register_envs() -> None:
    """Register every id once (idempotent)."""
    for env_id, (entry, vector_entry) in ENV_IDS.items():
        if env_id not in registry:
            register(id=env_id, entry_point=entry, vector_entry_point=vector_entry)
