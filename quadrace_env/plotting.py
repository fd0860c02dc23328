"""Drawing of gates, courses, the vehicle and state panels (matplotlib, imported lazily).

The one place that knows how to draw them; the trajectory analyser, the envs' renderer, the
controllers' and planners' CLIs, ``train`` and the studies all use it. NED data are drawn with
altitude ``-x3`` up.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from quadrace_env.course import Course, Gate
from quadrace_env.io import save_figure

__all__ = ["pyplot", "draw_gate", "draw_course", "draw_vehicle", "plot_state", "plot_plan",
           "ROTOR_COLORS", "AXIS_COLORS"]

#: rotor ``i`` is drawn (arm and thrust line) in ``ROTOR_COLORS[i]``
ROTOR_COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:red")
#: body axes b1, b2, b3
AXIS_COLORS = ("crimson", "seagreen", "royalblue")


def pyplot():
    """``matplotlib.pyplot`` on the Agg backend, or a clear error naming the package."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:  # pragma: no cover - matplotlib is a runtime dependency
        raise RuntimeError("plotting needs matplotlib: pip install matplotlib") from exc
    return plt


def _ned_to_plot(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    p = np.asarray(p)
    return p[..., 0], p[..., 1], -p[..., 2]


def draw_gate(ax, gate: Gate, *, color: str = "tab:green", samples: int = 60, **line_kw) -> None:
    """Inner and outer rims of a gate's collision cylinder at both faces (3-D axes).

    ``line_kw`` go to ``ax.plot`` (e.g. ``axlim_clip=True`` for a zoomed camera).
    """
    ang = np.linspace(0.0, 2.0 * np.pi, samples)
    ring = np.stack([np.zeros_like(ang), np.cos(ang), np.sin(ang)], axis=-1)
    for radius, lw in ((gate.inner_radius, 1.5), (gate.outer_radius, 0.8)):
        for face in (-0.5, 0.5):
            local = ring * radius + np.array([face * gate.length, 0.0, 0.0])
            pts = local @ gate.rotation.T + gate.position
            ax.plot(*_ned_to_plot(pts), color=color, lw=lw, alpha=0.8, **line_kw)


def draw_course(ax, course: Course, **line_kw) -> None:
    """Every gate, the start and the finish (``line_kw`` as in :func:`draw_gate`)."""
    for g in course.gates:
        draw_gate(ax, g, **line_kw)
    ax.scatter(*_ned_to_plot(course.start.position[None]), color="k", marker="o", label="start")
    ax.scatter(*_ned_to_plot(course.finish.position[None]), color="k", marker="x", label="finish")


def draw_vehicle(ax, pos: np.ndarray, rot: np.ndarray, rotor_positions: np.ndarray, *,
                 axis_length: float = 0.6, scale: float = 1.0) -> list:
    """The vehicle as rods from the centre to each rotor (8.4), plus its body axes.

    Each arm is drawn in its rotor's colour (:data:`ROTOR_COLORS`, as in the thrust plots) and
    the body axes ``b1, b2, b3`` in :data:`AXIS_COLORS`; returns the artists drawn.

    Args:
        ax: 3-D axes.
        pos: ``(3,)`` centre of mass, m (NED).
        rot: ``(3, 3)`` attitude, body (FRD) -> NED.
        rotor_positions: ``(4, 2)`` or ``(4, 3)`` rotor positions in the body frame, m (the
            layout's; a missing third coordinate is 0).
        axis_length: length of the drawn body axes, m (times ``scale``).
        scale: drawing magnification of the vehicle.
    """
    pos = np.asarray(pos, dtype=float)
    rot = np.asarray(rot, dtype=float)
    arts = []
    rp = np.asarray(rotor_positions, dtype=float)
    if rp.shape[-1] == 2:
        rp = np.concatenate([rp, np.zeros(rp.shape[:-1] + (1,))], axis=-1)
    for i, r in enumerate(rp):
        tip = pos + scale * rot @ r
        arts += ax.plot(*_ned_to_plot(np.stack([pos, tip])), color=ROTOR_COLORS[i % 4], lw=2.5)
        arts.append(ax.scatter(*_ned_to_plot(tip[None]), color=ROTOR_COLORS[i % 4], s=14))
    for k in range(3):
        end = pos + scale * axis_length * rot[:, k]
        arts += ax.plot(*_ned_to_plot(np.stack([pos, end])), color=AXIS_COLORS[k], lw=1.2)
    return arts


def plot_state(ax, name: str, t: np.ndarray, values: np.ndarray, labels: list[str], unit: str,
               *, style: str = "-", legend: bool = True,
               limits: tuple[float, float] | None = (0.0, 12.0)) -> None:
    """One state panel against time, one line per component.

    Rotor thrusts are drawn in the rotors' colours (:data:`ROTOR_COLORS`) with the limits;
    other states (attitude, position, velocity, ...) in the default cycle.
    """
    values = np.asarray(values)
    for i in range(values.shape[1]):
        colour = ROTOR_COLORS[i % 4] if name == "thrusts" else f"C{i}"
        ax.plot(t, values[:, i], style, color=colour, lw=1, label=labels[i])
    if name == "thrusts" and limits is not None:
        for lim in limits:
            ax.axhline(lim, color="k", ls="--", lw=0.8)
    ax.set(xlabel="t [s]", ylabel=f"{name.replace('_', ' ')} [{unit}]")
    ax.grid(alpha=0.3)
    if legend:
        ax.legend(fontsize=7, ncol=min(4, values.shape[1]), loc="upper right")


def plot_plan(course: Course, t: np.ndarray, pos: np.ndarray, thrusts: np.ndarray,
              path: str | Path, *, title: str = "", limits: tuple[float, float] = (0.0, 12.0),
              waypoints: np.ndarray | None = None) -> Path:
    """Course + path in 3-D beside the rotor thrusts against time; saved as ``path``.

    The picture is written atomically (:func:`quadrace_env.io.save_figure`), its folder made
    when missing; returns ``path``.
    """
    plt = pyplot()
    fig = plt.figure(figsize=(13, 5))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    draw_course(ax, course)
    ax.plot(*_ned_to_plot(pos), color="tab:blue", lw=1.5, label="trajectory")
    if waypoints is not None:
        ax.scatter(*_ned_to_plot(waypoints), color="tab:orange", s=12, label="waypoints")
    ax.set(xlabel="x1 north [m]", ylabel="x2 east [m]", zlabel="altitude -x3 [m]", title=title)
    ax.legend(fontsize=8)
    ax2 = fig.add_subplot(1, 2, 2)
    plot_state(ax2, "thrusts", t, thrusts, [f"rotor {i + 1}" for i in range(thrusts.shape[1])],
               "N", limits=limits)
    ax2.set_title("rotor thrusts (inverse dynamics)")
    fig.tight_layout()
    try:
        return save_figure(fig, path, dpi=110)  # atomic: a killed save leaves the old picture
    finally:
        plt.close(fig)
