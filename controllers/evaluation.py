"""Closed-loop evaluation: fly a reference with a controller under a disturbance, score it.

Library code under the controllers' CLI (``python -m controllers evaluate``), thesis 7.3's
reproduction and the studies. It takes a reference trajectory (:mod:`quadrace_env.trajectory`)
and never plans one: the caller does (the CLI, from the plan cache).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from controllers.tracking import make_controller
from quadrace_env.course import Course
from quadrace_env.disturbances import MomentStep, WithMoment, make_disturbance
from quadrace_env.io import atomic_path
from quadrace_env.simulate import SimLog, simulate, tracking_metrics
from quadrace_env.trajectory import Trajectory
from quadrace_env.vehicle import load_vehicle

__all__ = ["evaluate", "plot_log", "json_value"]


def json_value(v):
    """``v`` as a JSON value: arrays as lists, numpy scalars as Python ones, non-finite as None."""
    if isinstance(v, np.ndarray):
        v = v.tolist()
    if isinstance(v, float) and not np.isfinite(v):
        return None
    if isinstance(v, np.generic):
        return json_value(v.item())
    return v


def evaluate(reference: Trajectory, course: Course, controller: str, disturbance: str, *,
             wind_speed: float = 5.0, seed: int = 0, layout: str = "standard",
             position_noise: float = 0.0, latency: float = 0.0, sim_hz: float = 500.0,
             control_hz: float = 100.0, rotational_observer: bool = False,
             moment_disturbance: tuple | None = None) -> tuple[dict, SimLog]:
    """Fly ``reference`` on ``course`` once; returns ``(metrics dict, SimLog)``.

    The metrics are :func:`~quadrace_env.simulate.tracking_metrics` as JSON values (``None`` for
    a non-finite one) plus the settings. ``moment_disturbance`` adds a body moment step (N m,
    from t = 1 s) to the disturbance, for evaluating the rotational observer
    (``rotational_observer=True``, LESO only).
    """
    ref = reference
    vehicle = load_vehicle(layout)
    kw = {"rotational": True} if rotational_observer and controller == "leso" else {}
    ctl = make_controller(controller, vehicle, **kw)
    dist = make_disturbance(disturbance, wind_speed=wind_speed)
    if moment_disturbance is not None:
        dist = WithMoment(dist, MomentStep(value=moment_disturbance, t0=1.0))
    log = simulate(ref, ctl, vehicle=vehicle, disturbance=dist, rng=np.random.default_rng(seed),
                   sim_hz=sim_hz, control_hz=control_hz, position_noise=position_noise,
                   latency=latency, course=course)
    m = tracking_metrics(log, course)
    out = {k: json_value(np.asarray(v).tolist() if np.ndim(v) else np.asarray(v).item())
           for k, v in m.items()}
    if controller == "se3" or controller == "se3i":
        out["rms_estimate_error"] = None
    out.update({"course": course.name, "controller": controller, "disturbance": disturbance,
                "wind_speed": wind_speed if disturbance in ("wind", "dryden") else None,
                "seed": seed, "layout": layout, "lap_time_s": ref.duration,
                "rotational_observer": bool(kw), "moment_disturbance": moment_disturbance,
                "position_noise": position_noise, "latency": latency})
    return out, log


def plot_log(log, path: Path, title: str) -> None:
    """Position error per axis and total, disturbance and estimate."""
    from quadrace_env.plotting import plot_state, pyplot

    plt = pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(14, 3.8))
    err = log.pos - log.ref_pos
    plot_state(axes[0], "position_error", log.t, err, ["e1", "e2", "e3"], "m")
    axes[0].set_title("position error per axis")
    plot_state(axes[1], "tracking_error", log.t, 100 * np.linalg.norm(err, axis=-1)[:, None],
               ["|e_x|"], "cm")
    axes[1].set_title("position error magnitude")
    for i in range(3):
        axes[2].plot(log.t, log.force[:, i], label=f"D{i + 1}")
        if np.isfinite(log.d_hat).any():
            axes[2].plot(log.t, log.d_hat[:, i], "--", label=f"D{i + 1} estimate")
    axes[2].set(xlabel="t [s]", ylabel="N", title="disturbance and estimate")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    with atomic_path(path) as tmp:  # replaced whole or not at all
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


