"""The learning-curve picture: drawn from metrics.json, the panels the run's measures need."""

from __future__ import annotations

import json

import pytest

from train.__main__ import main
from train.curve import CURVE_FILE, plot_learning_curve


def _row(step, **kw):
    return {"timesteps": step, "wall_s": 10.0 * (1 + step / 1e6), "episode_reward": 1.0, **kw}


def _run(tmp_path, rows):
    (tmp_path / "metrics.json").write_text(json.dumps({"learning_curve": rows}))
    return tmp_path


def test_race_curve_draws_laps_and_lap_time_panels(tmp_path, monkeypatch):
    drawn = []
    import matplotlib.axes

    real = matplotlib.axes.Axes.plot
    monkeypatch.setattr(matplotlib.axes.Axes, "plot",
                        lambda self, *a, **k: drawn.append(k.get("label")) or real(self, *a, **k))
    run = _run(tmp_path, [_row(0, completion_rate=0.0, crash_rate=1.0, gates_passed_mean=0.0,
                               lap_time=None, rms_pos_error=None),
                          _row(2_000_000, completion_rate=1.0, crash_rate=0.0,
                               gates_passed_mean=5.0, lap_time=17.5, rms_pos_error=None)])
    path = plot_learning_curve(run)
    assert path == run / CURVE_FILE and path.stat().st_size > 1000
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert drawn == ["return", "completed laps (share)", "crashes (share)", "mean gates passed",
                     "median lap, s"]  # no position-error panel: every rms is null


def test_track_curve_draws_position_error(tmp_path, monkeypatch):
    drawn = []
    import matplotlib.axes

    real = matplotlib.axes.Axes.plot
    monkeypatch.setattr(matplotlib.axes.Axes, "plot",
                        lambda self, *a, **k: drawn.append((k.get("label"), list(a[1])))
                        or real(self, *a, **k))
    run = _run(tmp_path, [_row(0, rms_pos_error=0.012, max_pos_error=0.03, crash_rate=0.0),
                          _row(100_000, rms_pos_error=0.011, max_pos_error=0.02, crash_rate=0.0)])
    plot_learning_curve(run, tmp_path / "x.png")
    assert (tmp_path / "x.png").is_file() and not (tmp_path / CURVE_FILE).exists()
    labels = dict(drawn)
    assert labels["rms"] == pytest.approx([1.2, 1.1])  # in cm
    assert [k for k, _ in drawn] == ["return", "rms", "max", "crashes (share)"]


@pytest.mark.parametrize("content, message", [
    (None, "no readable metrics.json"),
    ("{not json", "no readable metrics.json"),
    ('{"learning_curve": []}', "holds no held-out evaluation yet"),
    ('{"learning_curve": [{"wall_s": 1.0}]}', "holds no held-out evaluation yet"),
    ("[1, 2]", "holds no held-out evaluation yet"),
])
def test_a_run_without_evaluations_is_a_clear_error(tmp_path, capsys, content, message):
    if content is not None:
        (tmp_path / "metrics.json").write_text(content)
    with pytest.raises(ValueError, match=message):
        plot_learning_curve(tmp_path)
    assert main(["curve", "--run-dir", str(tmp_path)]) == 1
    assert message in capsys.readouterr().err
    assert not (tmp_path / CURVE_FILE).exists()


def test_cli_writes_the_picture(tmp_path, capsys):
    run = _run(tmp_path, [_row(0, rms_pos_error=0.01)])
    assert main(["curve", "--run-dir", str(run)]) == 0
    assert (run / CURVE_FILE).is_file()
    assert f"saved {run / CURVE_FILE}" in capsys.readouterr().out
