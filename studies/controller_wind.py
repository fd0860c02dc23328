"""Controllers in wind over many seeds (the controllers issue's goals).

For each mean wind speed (default 3, 5, 8 m/s) and ``--seeds`` turbulent-field seeds, flies the
cached thesis-6.2 reference with SE(3), SE(3)+integral and LESO, plus still air and a noisy,
delayed case (5 mm position noise, 10 ms latency, 5 m/s wind). Prints the median and
interquartile range of the rms and max position errors and the LESO/SE(3) ratios.

    python studies/controller_wind.py [--seeds 20] [--speeds 3 5 8] [--out DIR] [--resume]

Every flight (case, seed, controller) is independent and seeded by its own seed, so
``python -m studies run controller_wind --workers N`` flies them on N processes (Ray) with the
same numbers. Each flight's metrics are checkpointed atomically in ``DIR/runs.json`` (keyed
``case|seed|controller``); ``--resume`` skips the flights already there (a start without it over
an earlier run's checkpoint is refused unless ``--overwrite``).
"""

from __future__ import annotations

import argparse

import numpy as np

from controllers.evaluation import evaluate
from planners.cache import cached_plan
from quadrace_env.cli import ArgumentParser, add_run_folder, at_least, positive_float, report_errors
from quadrace_env.course import load_course
from quadrace_env.distributed import map_tasks
from quadrace_env.io import atomic_write_json, resume_checkpoint

CONTROLLERS = ("se3", "se3i", "leso")
#: what the study writes in --out
OUTPUTS = ("runs.json", "summary.json")


def summarise(rows):
    out = {}
    for key in ("rms_pos_error", "max_pos_error"):
        v = np.array([r[key] for r in rows])
        out[key] = {"median": float(np.median(v)), "q25": float(np.percentile(v, 25)),
                    "q75": float(np.percentile(v, 75))}
    out["crashed"] = int(sum(bool(r["crashed"]) for r in rows))
    return out


def fly(course: str, controller: str, dist: str, speed: float, seed: int, noise: float,
        lat: float) -> dict:
    """One flight's metrics (``evaluate``'s dict; the wind field seeded by ``seed``)."""
    c = load_course(course)
    res, _ = evaluate(cached_plan(c), c, controller, dist, wind_speed=max(speed, 1e-3),
                      seed=seed, position_noise=noise, latency=lat)
    return res


def main(argv=None, *, workers: int = 1, address: str | None = None) -> int:
    """Run the study; ``workers``/``address`` as in :func:`quadrace_env.distributed.map_tasks`."""
    ap = ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--seeds", type=at_least(1), default=20)
    ap.add_argument("--speeds", type=positive_float, nargs="+", default=[3.0, 5.0, 8.0],
                    help="mean wind speeds, m/s (> 0; still air is always flown)")
    ap.add_argument("--course", default="thesis-6.2")
    add_run_folder(ap, "outputs/studies/controller_wind", OUTPUTS)
    args = ap.parse_args(argv)
    load_course(args.course)  # a bad course stops here, not in the first flight
    cases = [(f"wind {s:g} m/s", "wind", s, 0.0, 0.0) for s in args.speeds]
    cases += [("still air", "none", 0.0, 0.0, 0.0),
              ("wind 5 m/s + 5 mm noise + 10 ms latency", "wind", 5.0, 0.005, 0.01)]
    flights = {}
    for label, dist, speed, noise, lat in cases:
        for seed in range(args.seeds) if dist == "wind" else range(1):
            for c in CONTROLLERS:
                flights[f"{label}|{seed}|{c}"] = (args.course, c, dist, speed, seed, noise, lat)
    ckpt = args.out / "runs.json"
    runs: dict[str, dict] = {}
    saved = resume_checkpoint(ckpt, resume=args.resume, overwrite=args.overwrite,
                              keys=("course", "runs"))
    if saved is not None:
        if saved["course"] != args.course:
            ap.error(f"{ckpt} was made on course {saved['course']}; use another --out")
        runs = saved["runs"]
    todo = {k: v for k, v in flights.items() if k not in runs}
    for key, res in map_tasks(fly, todo, workers=workers, address=address, desc="flights",
                              done=len(flights) - len(todo)):
        runs[key] = res
        atomic_write_json(ckpt, {"course": args.course,
                                 "runs": {k: runs[k] for k in flights if k in runs}})
    table = {}
    for label, dist, _, _, _ in cases:
        seeds = range(args.seeds) if dist == "wind" else range(1)
        rows = {c: [runs[f"{label}|{seed}|{c}"] for seed in seeds] for c in CONTROLLERS}
        table[label] = {c: summarise(r) for c, r in rows.items()}
        s = table[label]
        print(f"\n{label} ({len(seeds)} seeds): median [IQR] of rms / max position error, m")
        for c in CONTROLLERS:
            r, m = s[c]["rms_pos_error"], s[c]["max_pos_error"]
            print(f"  {c:<5} rms {r['median']:.4f} [{r['q25']:.4f}, {r['q75']:.4f}]   "
                  f"max {m['median']:.4f} [{m['q25']:.4f}, {m['q75']:.4f}]   crashed "
                  f"{s[c]['crashed']}")
        ratio = s["leso"]["rms_pos_error"]["median"] / s["se3"]["rms_pos_error"]["median"]
        mratio = s["leso"]["max_pos_error"]["median"] / s["se3"]["max_pos_error"]["median"]
        print(f"  leso/se3: rms {ratio:.3f}, max {mratio:.3f}")
    atomic_write_json(args.out / "summary.json", table)
    print(f"\nsaved {ckpt} and {args.out / 'summary.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(report_errors("controller_wind", main))
