"""Quadrotor Trajectory Analyser (thesis 8.4): animated 3-D playback with synchronised state plots.

Inputs (several overlay, e.g. reference and flown):

* a planner ``.npz`` (:mod:`quadrace_env.trajectory`): position ... snap and heading; attitude and
  rotor thrusts come from the inverse dynamics of the file's layout (8.4's "flexible inputs");
* a position-only ``.npz`` (``t``, ``pos``, optional ``yaw``): the derivatives are taken from a
  quintic interpolating spline, then the inverse dynamics as above;
* a flight log (:mod:`quadrace_env.flightlog`: a closed-loop simulation saved by
  ``python -m controllers evaluate --log`` or an environment episode recorded by
  :class:`quadrace_env.envs.record.RecordFlight`): its own states and rotor commands are shown.

The 3-D view draws the course's gates with their collision regions, the vehicle as rods for its
layout's arms (8.4), each arm in its rotor's colour as in the thrust plot, its body axes, and the
path trail; beside it the chosen state plots with a moving time cursor. The camera is static
(whole course) or follows the vehicle. Output: GIF (Pillow, always available), MP4 (ffmpeg,
with a clear message when it is missing) or a PNG snapshot at one instant. Drawing goes through
:mod:`quadrace_env.plotting`, the one place that knows how to draw a gate, a vehicle and a state.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from quadrace_env.course import Course, load_course
from quadrace_env.flatness import inverse_dynamics
from quadrace_env.io import npz_meta, read_npz
from quadrace_env.rotations import matrix_to_euler
from quadrace_env.vehicle import load_vehicle

__all__ = ["Track", "load_track", "animate", "STATE_NAMES", "AnalyserError"]

STATE_NAMES = ("thrusts", "attitude", "position", "velocity", "acceleration", "speed",
               "tracking_error")


class AnalyserError(ValueError):
    """Bad analyser input or output request (the message says what to change)."""


@dataclass(frozen=True, eq=False)
class Track:
    """One input, sampled.

    Fields: ``t`` ``(K,)``; ``pos, vel, acc`` ``(K, 3)``; ``rot`` ``(K, 3, 3)``; ``thrusts``
    ``(K, 4)``; ``ref_pos`` ``(K, 3)`` or None; the layout and course names; the input kind.
    """

    label: str
    t: np.ndarray
    pos: np.ndarray
    vel: np.ndarray
    acc: np.ndarray
    rot: np.ndarray
    thrusts: np.ndarray
    ref_pos: np.ndarray | None
    layout: str
    course: str | None
    kind: str

    def at(self, time: float) -> int:
        """Index of the last sample at or before ``time``."""
        return int(np.clip(np.searchsorted(self.t, time, side="right") - 1, 0, len(self.t) - 1))

    def series(self, name: str) -> tuple[np.ndarray, list[str], str]:
        """``(values (K, m), legend labels, unit)`` of a state plot."""
        if name == "thrusts":
            return self.thrusts, [f"rotor {i + 1}" for i in range(4)], "N"
        if name == "attitude":
            return (np.rad2deg(np.unwrap(matrix_to_euler(self.rot), axis=0)),
                    ["roll", "pitch", "yaw"], "deg")
        if name in ("position", "velocity", "acceleration"):
            arr = {"position": self.pos, "velocity": self.vel, "acceleration": self.acc}[name]
            unit = {"position": "m", "velocity": "m/s", "acceleration": "m/s^2"}[name]
            return arr, ["x1", "x2", "x3"], unit
        if name == "speed":
            return np.linalg.norm(self.vel, axis=1)[:, None], ["speed"], "m/s"
        if name == "tracking_error":
            if self.ref_pos is None:
                return np.full((len(self.t), 1), np.nan), ["no reference"], "cm"
            return 100 * np.linalg.norm(self.pos - self.ref_pos, axis=1)[:, None], ["error"], "cm"
        raise AnalyserError(f"unknown state {name!r}; choose from {', '.join(STATE_NAMES)}")


def _flat_track(label, t, pos, vel, acc, jerk, snap, yaw, yaw_rate, yaw_acc, meta, kind) -> Track:
    layout = meta.get("layout") or meta.get("options", {}).get("layout", "standard")
    vehicle = load_vehicle(layout)
    flat = inverse_dynamics(acc, jerk, snap, yaw, yaw_rate, yaw_acc, vehicle=vehicle,
                            on_singular="nan")
    return Track(label, t, pos, vel, acc, np.nan_to_num(flat.rot), flat.thrusts, None, layout,
                 meta.get("course"), kind)


def load_track(path: str | Path, *, label: str | None = None) -> Track:
    """Load any analyser input (see the module docstring)."""
    from scipy.interpolate import make_interp_spline

    path = Path(path)
    try:
        data = read_npz(path, what="analyser input")
    except ValueError as exc:
        raise AnalyserError(str(exc)) from None
    label = label or path.stem
    meta = npz_meta(data)
    if "rot" in data.files:
        from quadrace_env.flightlog import load_flight_log

        log = load_flight_log(path)
        acc = np.gradient(log.vel, log.t, axis=0)
        return Track(label, log.t, log.pos, log.vel, acc, log.rot, log.thrusts, log.ref_pos,
                     log.meta.get("layout", "standard"), log.meta.get("course"), "flight")
    if "snap" in data.files:
        from quadrace_env.trajectory import load_trajectory

        tr = load_trajectory(path)
        a = tr.arrays
        return _flat_track(label, tr.t, a["pos"], a["vel"], a["acc"], a["jerk"], a["snap"],
                           a["yaw"], a["yaw_rate"], a["yaw_acc"], tr.meta, "plan")
    if "t" in data.files and "pos" in data.files:
        t = np.asarray(data["t"], dtype=float)
        pos = np.asarray(data["pos"], dtype=float)
        if pos.shape != (len(t), 3) or len(t) < 6 or np.any(np.diff(t) <= 0):
            raise AnalyserError(f"{path}: need increasing 't' (>= 6 samples) and 'pos' of shape "
                                f"({len(t)}, 3)")
        sp = make_interp_spline(t, pos, k=5)
        yaw = np.asarray(data["yaw"], dtype=float) if "yaw" in data.files else np.zeros(len(t))
        ys = make_interp_spline(t, np.unwrap(yaw), k=5)
        d = [sp.derivative(k)(t) for k in range(1, 5)]
        return _flat_track(label, t, pos, *d, yaw, ys.derivative(1)(t), ys.derivative(2)(t),
                           meta, "positions")
    raise AnalyserError(f"{path}: neither a planner trajectory (snap, yaw, ...), a flight log "
                        "(rot, omega, thrusts) nor positions (t, pos)")


def writer_for(out: Path):
    suffix = out.suffix.lower()
    if suffix == ".mp4" and shutil.which("ffmpeg") is None:
        raise AnalyserError("writing MP4 needs ffmpeg on the PATH (e.g. apt install ffmpeg); "
                            "write a .gif instead (always available through Pillow)")
    if suffix not in (".gif", ".mp4", ".png"):
        raise AnalyserError(f"--out must end in .gif, .mp4 or .png (got {out.name!r})")
    return suffix


def animate(inputs: list[Track], out: str | Path, *, course: Course | str | None = None,
            states: tuple[str, ...] = ("speed", "thrusts", "attitude"),
            camera: str = "static", speed: float = 1.0, fps: float = 10.0,
            frames: int | None = None, time: float | None = None, dpi: int = 72,
            progress: bool = True) -> dict:
    """Render ``inputs`` to ``out`` (``.gif``, ``.mp4`` or ``.png``); returns a summary.

    Args:
        inputs: tracks to overlay; the first sets the duration, the vehicle is drawn for each.
        out: output file; the suffix picks the encoder.
        course: course (name, file or object); default the first input's own.
        states: state plots beside the 3-D view (:data:`STATE_NAMES`).
        camera: ``static`` (whole course) or ``follow`` (a box around the first vehicle).
        speed: playback speed (simulated seconds per second of video).
        fps: frames per second of the video.
        frames: cap on the number of frames (evenly spaced over the lap).
        time: for ``.png``, the instant shown (default the middle of the lap), s.
        dpi: resolution.
        progress: show a progress bar while frames render.

    Returns:
        ``{"out", "frames", "size", "duration_s"}``.
    """
    from PIL import Image
    from tqdm import tqdm

    from quadrace_env.plotting import draw_course, draw_vehicle, plot_state, pyplot

    if not inputs:
        raise AnalyserError("give at least one input")
    for s in states:
        if s not in STATE_NAMES:
            raise AnalyserError(f"unknown state {s!r}; choose from {', '.join(STATE_NAMES)}")
    if camera not in ("static", "follow"):
        raise AnalyserError(f"camera must be 'static' or 'follow' (got {camera!r})")
    if not (speed > 0 and fps > 0):
        raise AnalyserError("speed and fps must be > 0")
    out = Path(out)
    kind = writer_for(out)
    if course is None:
        course = next((tr.course for tr in inputs if tr.course), None)
    if isinstance(course, str | Path):
        course = load_course(course)
    duration = float(inputs[0].t[-1] - inputs[0].t[0])
    t0 = float(inputs[0].t[0])
    if kind == ".png":
        times = np.array([t0 + (0.5 * duration if time is None else time)])
    else:
        n = max(2, int(np.ceil(duration / speed * fps)) + 1)
        if frames is not None:
            n = max(2, min(n, int(frames)))
        times = np.linspace(t0, t0 + duration, n)

    plt = pyplot()
    n_states = len(states)
    fig = plt.figure(figsize=(12 if n_states else 7, 6), dpi=dpi)
    ax = fig.add_axes((0.0, 0.02, 0.55 if n_states else 1.0, 0.96), projection="3d")
    clip = {"axlim_clip": camera == "follow"}
    if course is not None:
        draw_course(ax, course, **clip)
    all_pos = np.concatenate([tr.pos for tr in inputs])
    if course is not None:
        lo, hi = course.bounds(1.0)
        lo, hi = np.minimum(lo, all_pos.min(0)), np.maximum(hi, all_pos.max(0))
    else:
        lo, hi = all_pos.min(0) - 1.0, all_pos.max(0) + 1.0
    ax.set(xlabel="north [m]", ylabel="east [m]", zlabel="up [m]")
    trails, cursors = [], []
    for i, tr in enumerate(inputs):
        colour = f"C{(i + 4) % 10}"
        ax.plot(tr.pos[:, 0], tr.pos[:, 1], -tr.pos[:, 2], color=colour, lw=0.6, alpha=0.35,
                **clip)
        (line,) = ax.plot([], [], [], color=colour, lw=1.8, label=tr.label, **clip)
        trails.append(line)
    ax.legend(loc="upper left", fontsize=8)
    clock = ax.text2D(0.75, 0.95, "", transform=ax.transAxes, family="monospace", fontsize=10)
    state_axes = []
    for j, name in enumerate(states):
        h = 0.88 / n_states
        sax = fig.add_axes((0.62, 0.09 + (n_states - 1 - j) * h, 0.35, h * 0.7))
        for i, tr in enumerate(inputs):
            plot_state(sax, name, tr.t, *tr.series(name), style="-" if i == 0 else "--",
                       legend=(i == 0))
        cursors.append(sax.axvline(times[0], color="k", lw=0.8))
        if j < n_states - 1:
            sax.set_xlabel("")
        state_axes.append(sax)
    span = max(float(np.max(hi - lo)), 1e-3)
    scale = max(1.0, span / 15.0) if camera == "static" else 1.0
    rotors = [load_vehicle(tr.layout).layout.rotor_positions for tr in inputs]
    dynamic: list = []
    images = []
    iterator = tqdm(times, desc=f"rendering {out.name}", unit="frame", disable=not progress)
    for tt in iterator:
        for art in dynamic:
            art.remove()
        dynamic = []
        for i, tr in enumerate(inputs):
            k = tr.at(tt)
            trails[i].set_data_3d(tr.pos[:k + 1, 0], tr.pos[:k + 1, 1], -tr.pos[:k + 1, 2])
            dynamic += draw_vehicle(ax, tr.pos[k], tr.rot[k], rotors[i], scale=scale)
        if camera == "follow":
            c = inputs[0].pos[inputs[0].at(tt)]
            half = 3.0
            ax.set(xlim=(c[0] - half, c[0] + half), ylim=(c[1] - half, c[1] + half),
                   zlim=(-c[2] - half, -c[2] + half))
            ax.set_box_aspect((1, 1, 1))
        else:
            ax.set(xlim=(lo[0], hi[0]), ylim=(lo[1], hi[1]), zlim=(-hi[2], -lo[2]))
            ax.set_box_aspect(np.maximum(hi - lo, 1e-3))
        for cur in cursors:
            cur.set_xdata([tt, tt])
        clock.set_text(f"t = {tt - t0:5.2f} s")
        fig.canvas.draw()
        images.append(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())
    plt.close(fig)
    out.parent.mkdir(parents=True, exist_ok=True)
    if kind == ".png":
        Image.fromarray(images[0]).save(out)
    elif kind == ".gif":
        pil = [Image.fromarray(im) for im in images]
        pil[0].save(out, save_all=True, append_images=pil[1:], duration=int(1000 / fps), loop=0)
    else:  # pragma: no cover - needs ffmpeg
        import subprocess

        h, w = images[0].shape[:2]
        cmd = ["ffmpeg", "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24",
               "-s", f"{w}x{h}", "-r", str(fps), "-i", "-", "-pix_fmt", "yuv420p", "-vf",
               "pad=ceil(iw/2)*2:ceil(ih/2)*2", str(out)]
        subprocess.run(cmd, input=b"".join(im.tobytes() for im in images), check=True)
    return {"out": str(out), "frames": len(images), "size": list(images[0].shape[1::-1]),
            "duration_s": duration}
