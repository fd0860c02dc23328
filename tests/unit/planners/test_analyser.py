"""Quadrotor Trajectory Analyser: inputs, GIF/PNG output, the vehicle where it should be."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest
from PIL import Image

import quadrace_env  # noqa: F401
from planners.__main__ import main as planners_main
from planners.analyser import AnalyserError, animate, load_track
from quadrace_env.dynamics import hover_state
from quadrace_env.envs.record import RecordFlight
from quadrace_env.simulate import simulate
from quadrace_env.vehicle import load_vehicle


def _circle(tmp_path, *, radius=4.0, period=8.0, n=161):
    t = np.linspace(0.0, period, n)
    w = 2 * np.pi / period
    pos = np.stack([radius * np.cos(w * t), radius * np.sin(w * t), np.full(n, -2.0)], axis=1)
    path = tmp_path / "circle.npz"
    np.savez(path, t=t, pos=pos, yaw=np.zeros(n), meta=np.array(json.dumps({"layout": "cross"})))
    return path, t, pos, w


def test_positions_input_gets_attitude_and_thrusts_from_inverse_dynamics(tmp_path):
    path, t, pos, w = _circle(tmp_path)
    tr = load_track(path)
    assert tr.kind == "positions" and tr.layout == "cross"
    k = slice(20, -20)  # away from the spline's free ends
    # uniform circular motion: |a| = r w^2 towards the centre, speed r w
    np.testing.assert_allclose(np.linalg.norm(tr.acc[k], axis=1), 4.0 * w**2, rtol=1e-3)
    np.testing.assert_allclose(np.linalg.norm(tr.vel[k], axis=1), 4.0 * w, rtol=1e-4)
    v = load_vehicle("cross")
    total = tr.thrusts[k].sum(axis=1)  # collective = m |g e3 - a|
    np.testing.assert_allclose(total, v.mass * np.hypot(v.gravity, 4.0 * w**2), rtol=1e-3)


def test_gif_has_the_requested_frames_and_size(tmp_path):
    path, *_ = _circle(tmp_path)
    out = tmp_path / "a.gif"
    summary = animate([load_track(path)], out, states=("speed", "thrusts"), frames=6, dpi=50,
                      progress=False)
    img = Image.open(out)
    assert img.n_frames == 6 == summary["frames"]
    assert img.size == (600, 300) == tuple(summary["size"])


def _rotor_pixels(png):
    rgb = np.asarray(Image.open(png).convert("RGB")).astype(int)
    # tab:orange (rotor 2) and tab:red (rotor 4): nothing else in the 3-D view uses them
    mask = np.zeros(rgb.shape[:2], dtype=bool)
    for colour in ((255, 127, 14), (214, 39, 40)):
        mask |= np.abs(rgb - np.array(colour)).sum(axis=2) < 40
    return np.argwhere(mask)


def test_png_snapshot_shows_the_vehicle_at_the_requested_time(tmp_path):
    path, *_ = _circle(tmp_path)
    tr = load_track(path)
    a, b = tmp_path / "a.png", tmp_path / "b.png"
    animate([tr], a, states=(), time=0.0, progress=False)
    animate([tr], b, states=(), time=4.0, progress=False)  # half a lap: the far side
    pa, pb = _rotor_pixels(a), _rotor_pixels(b)
    assert len(pa) > 10 and len(pb) > 10
    assert np.linalg.norm(pa.mean(axis=0) - pb.mean(axis=0)) > 50  # pixels moved with it
    blank = np.asarray(Image.open(a).convert("RGB"))
    assert len(np.unique(blank.reshape(-1, 3), axis=0)) > 20  # not an empty canvas


def test_missing_ffmpeg_gives_the_documented_message(tmp_path, monkeypatch, capsys):
    import planners.analyser as analyser

    path, *_ = _circle(tmp_path)
    monkeypatch.setattr(analyser.shutil, "which", lambda name: None)
    with pytest.raises(AnalyserError, match="MP4 needs ffmpeg.*write a .gif"):
        animate([load_track(path)], tmp_path / "a.mp4", progress=False)
    assert planners_main(["animate", str(path), "--out", str(tmp_path / "a.mp4")]) == 1
    assert "ffmpeg" in capsys.readouterr().err
    with pytest.raises(AnalyserError, match="unknown state"):
        animate([load_track(path)], tmp_path / "a.gif", states=("rpm",), progress=False)


def test_flight_logs_from_simulate_and_from_an_env_episode(tmp_path):
    v = load_vehicle("standard")

    class Hold:
        name = "hold"

        def reset(self, state, mask=None):
            pass

        def command(self, state, point, dt, feedforward=None):
            from controllers.tracking import ControlOutput

            thr = np.full(state.pos.shape[:-1] + (4,), v.hover_thrust)
            return ControlOutput(thr, thr, np.zeros(state.pos.shape[:-1], bool))

    class Still:
        duration = 1.0

        def evaluate(self, t):
            from quadrace_env.trajectory import TrajectoryPoint

            z = np.zeros((len(np.atleast_1d(t)), 3))
            y = np.zeros(len(np.atleast_1d(t)))
            return TrajectoryPoint(z, z, z, z, z, y, y, y)

    log = simulate(Still(), Hold(), vehicle=v, state=hover_state(vehicle=v))
    log.save(tmp_path / "sim.npz", meta={"layout": "standard"})
    tr = load_track(tmp_path / "sim.npz")
    assert tr.kind == "flight" and np.allclose(tr.thrusts, v.hover_thrust)
    assert np.abs(tr.pos).max() < 1e-9  # hover holds
    env = RecordFlight(gym.make("quadrace/Race-v0", start_noise=0.0), tmp_path / "episodes")
    env.reset(seed=0)
    for _ in range(20):
        env.step(np.full(4, -1.0, np.float32))  # free fall
    env.close()
    rec = load_track(env.paths[0])
    assert len(rec.t) == 21 and rec.course == "thesis-8.1"
    assert rec.pos[-1, 2] == pytest.approx(0.5 * 9.81 * 0.2**2, rel=1e-9)
    assert np.all(rec.thrusts == 0.0)
    out = tmp_path / "overlay.gif"
    assert planners_main(["animate", str(env.paths[0]), str(tmp_path / "sim.npz"), "--frames",
                          "3", "--states", "position,tracking_error", "--out", str(out)]) == 0
    assert Image.open(out).n_frames == 3
