"""Extension points: the environment ids, and the planner that makes a course's reference.

The env ids are string entry points, as Gymnasium's registry takes them: registering imports
no environment module (they sit in :mod:`quadrace_env.envs`, above the core). A course's
reference comes from whichever package registers a function in the package entry-point group
:data:`REFERENCE_PLANNERS` (``pyproject.toml``: the planners' plan cache): the core declares
the extension point and the provider registers itself as package metadata, so the core and the
controllers that fly a reference import no planner (dependency inversion, as pytest's plugins).
"""

from __future__ import annotations

import warnings
from importlib import metadata

from gymnasium.envs.registration import register, registry

from quadrace_env.course import Course

__all__ = ["ENV_IDS", "OWN_PLANNER", "REFERENCE_PLANNERS", "TRACK_REFERENCE_DIGEST",
           "planned_reference", "register_envs"]

#: the entry-point group of reference planners:
#: ``function(course, *, layout, heading, thrust_max) -> Trajectory``
REFERENCE_PLANNERS = "quadrace.reference_planners"
#: the toolkit's own entry in that group (preferred over any other package's)
OWN_PLANNER = "planners.cache:plan_reference"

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


def planned_reference(course: str | Course, *, layout: str = "standard",
                      heading: str = "fixed", thrust_max: float | None = None):
    """The minimum-time reference (a ``Trajectory``) of ``course``, a name, file or Course.

    From the planner registered under :data:`REFERENCE_PLANNERS`: the toolkit's own
    (:data:`OWN_PLANNER`, the planners' plan cache: a shipped course and options get the
    shipped reference) unless it is not installed; another package's is used only then, with
    a warning that names it.

    Raises:
        ValueError: no planner is registered or it cannot be imported (the message says what
            to install), or the plan failed (the planner's error, naming the gate, constraint
            or stage).
    """
    found = sorted(metadata.entry_points(group=REFERENCE_PLANNERS), key=lambda e: e.name)
    if not found:
        raise ValueError(f"no reference planner is installed (entry-point group "
                         f"{REFERENCE_PLANNERS!r}); install the toolkit with its planners "
                         "(pip install -e .), or fly a trajectory file you planned elsewhere")
    own = [e for e in found if e.value == OWN_PLANNER]
    entry = own[0] if own else found[0]
    if not own:
        warnings.warn(f"the toolkit's planner ({OWN_PLANNER}) is not registered; planning "
                      f"with {entry.name!r} = {entry.value!r} from "
                      f"{_distribution(entry)}", stacklevel=2)
    try:
        plan = entry.load()
    except (ImportError, AttributeError) as exc:
        raise ValueError(f"the reference planner {entry.name!r} = {entry.value!r} (from "
                         f"{_distribution(entry)}) cannot be loaded ({type(exc).__name__}: "
                         f"{exc}); reinstall or remove that package") from None
    return plan(course, layout=layout, heading=heading, thrust_max=thrust_max)


def _distribution(entry: metadata.EntryPoint) -> str:
    """The name of the package that registered ``entry`` (or "an unknown package")."""
    dist = getattr(entry, "dist", None)
    return f"package {dist.name!r}" if dist is not None else "an unknown package"


def register_envs() -> None:
    """Register every id once (idempotent)."""
    for env_id, (entry, vector_entry) in ENV_IDS.items():
        if env_id not in registry:
            register(id=env_id, entry_point=entry, vector_entry_point=vector_entry)
