"""Rendering of the environments (matplotlib, imported lazily): a 3-D view and a state panel.

The 3-D view shows the course's gates as hoops (inner and outer rims of the collision
cylinders), the vehicle as its layout's arms with body axes (:func:`quadrace_env.plotting.draw_vehicle`),
the reference trail (``Track-v0``) and the flown trail; the panel shows time, speed and the
rotor thrusts as bars in the rotors' colours. ``rgb_array`` returns ``(H, W, 3)`` uint8 frames;
``human`` draws in a matplotlib window (on a machine without a display matplotlib falls back to
a non-interactive backend and nothing is shown).
"""

from __future__ import annotations

import numpy as np

__all__ = ["EnvRenderer"]


def _pyplot(mode: str):
    try:
        import matplotlib

        if mode == "rgb_array":
            matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:  # pragma: no cover - matplotlib is a runtime dependency
        raise ImportError("rendering needs matplotlib: pip install matplotlib") from exc
    return plt


class EnvRenderer:
    """Draws member 0 of a core (see the module docstring)."""

    def __init__(self, core, *, mode: str = "rgb_array", size: tuple[float, float] = (9.0, 5.0),
                 dpi: int = 80):
        from quadrace_env.plotting import ROTOR_COLORS, draw_course

        self.plt = _pyplot(mode)
        self.core = core
        self.mode = mode
        if mode == "human":
            self.plt.ion()
        self.fig = self.plt.figure(figsize=size, dpi=dpi)
        self.ax = self.fig.add_axes((0.0, 0.0, 0.64, 1.0), projection="3d")
        self.panel = self.fig.add_axes((0.8, 0.12, 0.18, 0.6))
        draw_course(self.ax, core.course)
        lo, hi = core.course.bounds(1.0)
        self.ax.set(xlim=(lo[0], hi[0]), ylim=(lo[1], hi[1]), zlim=(-hi[2], -lo[2]),
                    xlabel="north [m]", ylabel="east [m]", zlabel="up [m]")
        self.ax.set_box_aspect(np.maximum(hi - lo, 1e-3))
        self.scale = max(1.0, float(np.max(hi - lo)) / 15.0)  # magnify the vehicle on big courses
        st = core.render_state()
        if st.get("reference") is not None:
            ref = st["reference"]
            self.ax.plot(ref[:, 0], ref[:, 1], -ref[:, 2], "k--", lw=0.8, label="reference")
        self.bars = self.panel.bar(range(1, 5), np.zeros(4), color=ROTOR_COLORS)
        thrust_max = core.vehicle.thrust_max
        self.panel.set(ylim=(0, thrust_max * 1.05), xticks=range(1, 5), xlabel="rotor",
                       ylabel="thrust [N]")
        self.panel.axhline(thrust_max, color="k", ls="--", lw=0.8)
        self.text = self.fig.text(0.74, 0.8, "", family="monospace", fontsize=9)
        self.dynamic: list = []
        self.trail_line = None

    def clear(self) -> None:
        """Forget the drawn trail (a new episode)."""
        if self.trail_line is not None:
            self.trail_line.remove()
            self.trail_line = None

    def draw(self):
        """Update the vehicle, trail and panel; an ``(H, W, 3)`` frame for ``rgb_array``."""
        from quadrace_env.plotting import draw_vehicle

        st = self.core.render_state()
        for art in self.dynamic:
            art.remove()
        self.dynamic = draw_vehicle(self.ax, st["pos"], st["rot"],
                                    self.core.vehicle.layout.rotor_positions, scale=self.scale)
        trail = st["trail"]
        if len(trail) > 1:
            if self.trail_line is None:
                (self.trail_line,) = self.ax.plot(trail[:, 0], trail[:, 1], -trail[:, 2],
                                                  color="tab:purple", lw=1.2, label="flown")
            else:
                self.trail_line.set_data_3d(trail[:, 0], trail[:, 1], -trail[:, 2])
        for bar, f in zip(self.bars, st["thrusts"], strict=True):
            bar.set_height(float(f))
        speed = float(np.linalg.norm(st["vel"]))
        lines = [f"t     {st['time']:6.2f} s", f"speed {speed:6.2f} m/s"]
        if "target_gate" in st:
            lines.append(f"gate  {st['target_gate']:3d}/{len(self.core.course.gates)}")
        if "error" in st:
            lines.append(f"error {100 * st['error']:6.1f} cm")
        self.text.set_text("\n".join(lines))
        self.fig.canvas.draw()
        if self.mode == "human":
            self.plt.pause(1e-3)
            return None
        return np.asarray(self.fig.canvas.buffer_rgba())[..., :3].copy()

    def close(self) -> None:
        """Close the figure."""
        self.plt.close(self.fig)
