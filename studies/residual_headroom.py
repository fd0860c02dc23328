"""Where a residual force over LESO has room to act: thrust headroom and the PD teacher's gain.

The residual policies of ``train`` add a force to LESO's desired force, distilled from the
headroom-scheduled PD teacher (:class:`train.teacher.HeadroomGainTeacher`), which fades out as
the base collective nears the rotors' limit (1.13 m g in all for the thesis's vehicle). This
study flies Track-v0 with LESO alone and with the teacher in a few settings (fade-out point
``f_hi``, gains as shipped or doubled) on thesis-8.1 and on procedural courses, at one mean wind
speed, and prints for each course the share of control steps whose base collective is at or
above 1.0 and 1.08 m g, and each teacher's median rms position error against LESO's. It shows
why a teacher-distilled residual that helps on thesis-8.1 stays near LESO on the procedural
courses (issue 33's generalist residual; ``docs/results.md``, "Generalist residual").

    python studies/residual_headroom.py [--wind 5] [--episodes 10] [--seed 2000] [--course-seeds 0-9]
        [--plan-thrust-limit N] [--out outputs/studies/residual_headroom.json] [--resume | --overwrite]

``--plan-thrust-limit N`` flies references planned with each rotor limited to N (Track-v0's
``plan_options = {thrust_max = N}``; the vehicle flies with its full rotors), which leaves the
base controller headroom. The procedural courses' references come from the reference bank (planned on
first use; ``python -m planners bank --plan-options '{"thrust_max": N}'`` pre-plans them). Each
course's row is written to the JSON as it finishes (atomically); ``--resume`` skips those there.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

import quadrace_env  # noqa: F401  (registers the ids)
from quadrace_env.cli import (
    ArgumentParser,
    add_resume_options,
    at_least,
    output_file,
    positive_float,
    report_errors,
)
from quadrace_env.envs.observation import TRACK_OBSERVATION, layout_slices
from quadrace_env.io import atomic_write_json, resume_checkpoint
from quadrace_env.procedural import parse_seed_range
from quadrace_env.vehicle import load_vehicle
from train.episodes import ZeroPolicy, run_episodes
from train.teacher import make_teacher

#: the residual env's settings (track_residual.toml's)
RESIDUAL = {"base_controller": "leso", "disturbance": "wind", "residual_mode": "force",
            "residual_scale": [4.0, 4.0, 4.0, 0.02]}
#: the teacher settings flown: (kp per kg, kd per kg, f_hi in m g); the first is the shipped one
TEACHERS = ((10.0, 4.0, 1.0), (10.0, 4.0, 1.05), (10.0, 4.0, 1.2), (20.0, 8.0, 1.0),
            (20.0, 8.0, 1.2))
FIELDS = layout_slices(TRACK_OBSERVATION)


class _Recorded(ZeroPolicy):
    """LESO alone (zero residual), keeping every step's base collective (m g)."""

    def __init__(self):
        self.collective: list[np.ndarray] = []

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        self.collective.append(obs[:, FIELDS["base_command"].start].copy())
        return super().__call__(obs)


def fly(course_kwargs: dict, wind: float, episodes: int, policy, seed: int) -> np.ndarray:
    """Per-episode rms position error, m (:func:`train.episodes.run_episodes`).

    With ``course="random"``, episode ``i`` flies course seed ``lo + i mod (hi - lo + 1)`` of
    ``course_kwargs["course_seeds"] = (lo, hi)``, so every course of the range is flown.
    """
    options = None
    if course_kwargs.get("course") == "random":
        lo, hi = course_kwargs["course_seeds"]
        options = {"course_seed": lo + np.arange(episodes) % (hi - lo + 1)}
    out = run_episodes(policy, "quadrace/Track-v0", {**RESIDUAL, "wind_speed": wind,
                                                     **course_kwargs},
                       range(seed, seed + episodes), options=options)
    return out["rms_pos_error"]


def course_row(name: str, course_kwargs: dict, wind: float, episodes: int,
               seed: int = 2000) -> dict:
    """One course: LESO's rms and headroom, then each teacher setting's rms.

    The episodes are seeded ``seed, seed + 1, ...``.
    """
    leso = _Recorded()
    rms = fly(course_kwargs, wind, episodes, leso, seed)
    c = np.concatenate(leso.collective)  # every member's step until the last episode ends
    row = {"course": name, "leso_rms_m": float(np.median(rms)),
           "collective_at_least_1.0": float(np.mean(c >= 1.0)),
           "collective_at_least_1.08": float(np.mean(c >= 1.08)), "teachers": []}
    print(f"{name}: LESO median rms {100 * row['leso_rms_m']:.3f} cm; base collective >= 1.0 m g "
          f"on {100 * row['collective_at_least_1.0']:.1f} % of steps, >= 1.08 m g on "
          f"{100 * row['collective_at_least_1.08']:.1f} %", flush=True)
    for kp, kd, f_hi in TEACHERS:
        teacher = make_teacher({"kind": "headroom_gain", "kp": kp, "kd": kd, "f_hi": f_hi,
                                "width": 0.08}, RESIDUAL)
        r = float(np.median(fly(course_kwargs, wind, episodes, teacher, seed)))
        row["teachers"].append({"kp": kp, "kd": kd, "f_hi": f_hi, "rms_m": r,
                                "vs_leso": r / row["leso_rms_m"]})
        print(f"  teacher kp {kp:g} kd {kd:g} f_hi {f_hi:g}: median rms {100 * r:.3f} cm "
              f"({r / row['leso_rms_m']:.2f}x LESO)", flush=True)
    return row


def run(args) -> int:
    """The study for parsed ``args`` (see :func:`main`)."""
    seeds = parse_seed_range(args.course_seeds, "--course-seeds")
    settings = {"wind": args.wind, "episodes": args.episodes, "seed": args.seed,
                "course_seeds": [seeds[0], seeds[-1]]}
    planned = {}
    if args.plan_thrust_limit is not None:  # named before any file is read or anything flies
        load_vehicle().with_rotor_limit(args.plan_thrust_limit, "--plan-thrust-limit")
        settings["plan_thrust_limit"] = args.plan_thrust_limit
        planned = {"plan_options": {"thrust_max": args.plan_thrust_limit}}
    data = resume_checkpoint(args.out, resume=args.resume, overwrite=args.overwrite,
                             keys=("rows",)) or {}
    if data and data.get("settings") != settings:
        raise ValueError(f"{args.out} was run with {data.get('settings')}, not {settings}: "
                         "resume with those options, or --overwrite to start afresh there")
    data["settings"] = settings
    rows = data.setdefault("rows", [])
    done = {r.get("course") for r in rows if isinstance(r, dict)}
    for name, kw in (("thesis-8.1", {"course": "thesis-8.1"}),
                     (f"course seeds {seeds[0]}-{seeds[-1]}",
                      {"course": "random", "course_seeds": (seeds[0], seeds[-1])})):
        if name not in done:
            rows.append(course_row(name, {**kw, **planned}, args.wind, args.episodes,
                                   args.seed))
            atomic_write_json(args.out, data)
    print(f"saved {args.out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--wind", type=positive_float, default=5.0, help="mean wind speed, m/s")
    ap.add_argument("--episodes", type=at_least(1), default=10, help="episodes per setting")
    ap.add_argument("--seed", type=at_least(0), default=2000,
                    help="first episode seed (default 2000: validation seeds, never the test "
                         "seeds 1000-1019 of the shipped evaluations)")
    ap.add_argument("--course-seeds", default="0-9",
                    help="procedural course seeds FIRST-LAST, flown in turn by the episodes")
    ap.add_argument("--plan-thrust-limit", type=positive_float, default=None,
                    help="fly references planned with each rotor limited to this, N (default: "
                         "the envs' references, planned at the vehicle's rotor limit)")
    ap.add_argument("--out", type=output_file(".json file"),
                    default=Path("outputs/studies/residual_headroom.json"),
                    help="the results, rewritten after every course")
    add_resume_options(ap)
    return report_errors("residual_headroom", run, ap.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
