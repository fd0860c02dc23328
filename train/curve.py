"""A run's learning curve as a picture: ``RUN/learning_curve.png`` from ``RUN/metrics.json``.

``fit`` records a held-out evaluation every ``eval_every`` env steps in ``metrics.json``'s
``learning_curve``; :func:`plot_learning_curve` draws the episode return and the task's own
measures against env steps (the wall-clock minutes on the top axis): for a racing run the share
of completed laps, the gates passed and the lap time, for a tracking run (one whose evaluations
have position errors) the rms and max position error and the crash rate. A shipped policy's
README shows it. Run by ``train fit`` at the end of training, and by ``python -m train curve
--run-dir RUN`` for a run stopped early.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from quadrace_env.io import read_json, save_figure
from train.config import is_int, is_number

__all__ = ["CURVE_FILE", "PANELS", "plot_learning_curve", "read_learning_curve"]

CURVE_FILE = "learning_curve.png"

_RETURN = ("held-out episode return", [("episode_reward", "return", 1.0)])
#: the panels of a racing run and of a tracking run (one with position errors):
#: (title, [(metrics.json key, label, scale)]), each curve drawn where its values are numbers
PANELS = {
    "race": (_RETURN,
             ("laps", [("completion_rate", "completed laps (share)", 1.0),
                       ("crash_rate", "crashes (share)", 1.0)]),
             ("gates passed", [("gates_passed_mean", "mean gates passed", 1.0)]),
             ("lap time, s", [("lap_time", "median lap, s", 1.0)])),
    "track": (_RETURN,
              ("position error, cm", [("rms_pos_error", "rms", 100.0),
                                      ("max_pos_error", "max", 100.0)]),
              ("crashes", [("crash_rate", "crashes (share)", 1.0)])),
}


def read_learning_curve(run: str | Path) -> list[dict]:
    """The held-out evaluations in ``run``'s ``metrics.json`` (rows with their env step).

    Raises:
        ValueError: ``metrics.json`` is missing or unreadable (the message names it).
    """
    run = Path(run)
    try:
        data = read_json(run / "metrics.json")
    except (ValueError, OSError) as exc:
        raise ValueError(f"{run}: no readable metrics.json ({exc}); train it with python -m "
                         "train fit first") from None
    rows = data.get("learning_curve") if isinstance(data, dict) else None
    return ([r for r in rows if isinstance(r, dict) and is_int(r.get("timesteps"))]
            if isinstance(rows, list) else [])


def _values(rows: list[dict], key: str, scale: float) -> tuple[np.ndarray, np.ndarray]:
    pts = [(r["timesteps"], r[key] * scale) for r in rows if is_number(r.get(key))]
    if not pts:
        return np.empty(0), np.empty(0)
    x, y = zip(*pts, strict=True)
    return np.asarray(x, dtype=float), np.asarray(y, dtype=float)


def plot_learning_curve(run_dir: str | Path, out: str | Path | None = None, *,
                        title: str | None = None) -> Path:
    """Draw ``run_dir``'s learning curve to ``out`` (default ``RUN/learning_curve.png``).

    Raises:
        ValueError: ``metrics.json`` is missing, unreadable or holds no evaluation.
    """
    from quadrace_env.plotting import pyplot

    run = Path(run_dir)
    rows = read_learning_curve(run)
    if not rows:
        raise ValueError(f"{run}/metrics.json holds no held-out evaluation yet (its "
                         "learning_curve is empty); wait for the run's first evaluation")
    kind = "track" if _values(rows, "rms_pos_error", 1.0)[0].size else "race"
    panels = [(name, [(k, lab, s) for k, lab, s in keys if _values(rows, k, s)[0].size])
              for name, keys in PANELS[kind]]
    panels = [(name, keys) for name, keys in panels if keys]
    plt = pyplot()
    fig, axes = plt.subplots(len(panels), 1, figsize=(7, 2.1 * len(panels) + 0.6), sharex=True,
                             squeeze=False)
    for ax, (name, keys) in zip(axes[:, 0], panels, strict=True):
        for key, label, scale in keys:
            x, y = _values(rows, key, scale)
            ax.plot(x / 1e6, y, marker=".", label=label)
        ax.set_ylabel(name, fontsize=8)
        ax.grid(alpha=0.3)
        if len(keys) > 1:
            ax.legend(fontsize=7)
    axes[-1, 0].set_xlabel("env steps, millions")
    steps = np.array([r["timesteps"] for r in rows], dtype=float)
    wall = np.array([r.get("wall_s", np.nan) for r in rows], dtype=float)
    top = axes[0, 0]
    ok = np.isfinite(wall)
    if ok.sum() >= 2 and np.all(np.diff(steps[ok]) > 0):
        from matplotlib.ticker import MaxNLocator

        sec = top.secondary_xaxis(
            "top", functions=(lambda s: np.interp(s * 1e6, steps[ok], wall[ok] / 60.0),
                              lambda m: np.interp(m * 60.0, wall[ok], steps[ok]) / 1e6))
        lo, hi = wall[ok].min() / 60.0, wall[ok].max() / 60.0
        sec.set_xticks([t for t in MaxNLocator(5).tick_values(lo, hi) if lo <= t <= hi])
        sec.set_xlabel("training wall clock, min (this run's machine)", fontsize=8)
    fig.suptitle(title or f"{run.name}: held-out evaluations", fontsize=10)
    fig.tight_layout()
    path = save_figure(fig, out if out is not None else run / CURVE_FILE, dpi=100)
    plt.close(fig)
    return path
