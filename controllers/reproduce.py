"""Thesis 7.3: both controllers under the square-wave, sinusoidal and wind disturbances.

Reference: thesis-6.2 planned with the B-spline mapping and fixed heading (Figure 6.11's
reference). Prints rms and max position error of each controller per disturbance and the ratio
LESO / SE(3) (thesis: LESO max error about half of SE(3)'s in wind, lower for the sinusoid,
lower overall for the square wave), and saves Figures 7.1/7.2/7.4-style plots.
"""

from __future__ import annotations

from pathlib import Path

from controllers.evaluation import evaluate, plot_log
from quadrace_env.course import load_course
from quadrace_env.io import atomic_write_json
from quadrace_env.trajectory import Trajectory

#: the course of the thesis's controller evaluation
REFERENCE_COURSE = "thesis-6.2"

#: the files :func:`reproduce` writes in its output folder
OUTPUTS = ("reproduce.json",) + tuple(f"{dist}_{ctl}.png" for dist in ("square", "sine", "wind")
                                      for ctl in ("se3", "leso"))


def reproduce(reference: Trajectory, out: Path) -> dict:
    """Fly ``reference`` (thesis-6.2's); print the table, save JSON and figures under ``out``."""
    course = load_course(REFERENCE_COURSE)
    rows = {}
    print(f"{'disturbance':<12}{'controller':<12}{'rms m':>9}{'max m':>9}{'est N':>9}{'sat':>7}")
    for dist in ("square", "sine", "wind"):
        for ctl in ("se3", "leso"):
            res, log = evaluate(reference, course, ctl, dist, wind_speed=5.0, seed=0)
            rows[f"{dist}|{ctl}"] = res
            est = res["rms_estimate_error"]
            print(f"{dist:<12}{ctl:<12}{res['rms_pos_error']:>9.4f}{res['max_pos_error']:>9.4f}"
                  f"{(est if est is not None else float('nan')):>9.3f}"
                  f"{res['saturation_fraction']:>7.2f}", flush=True)
            plot_log(log, out / f"{dist}_{ctl}.png", f"{ctl} under {dist} (thesis-6.2)")
        a, b = rows[f"{dist}|leso"], rows[f"{dist}|se3"]
        print(f"{'':<12}{'leso/se3':<12}{a['rms_pos_error'] / b['rms_pos_error']:>9.3f}"
              f"{a['max_pos_error'] / b['max_pos_error']:>9.3f}")
    atomic_write_json(out / "reproduce.json", rows)
    print(f"saved {out / 'reproduce.json'} and figures in {out}")
    return rows
