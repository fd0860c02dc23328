"""quadrace_env.distributed and ``python -m studies run``: serial == Ray, resume, faults, no Ray.

The Ray tests start a 2-CPU Ray on this machine (about 10 s each) and skip when Ray (the
``cluster`` extra) is not installed.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import pytest

from quadrace_env.distributed import check_workers, map_tasks
from studies.__main__ import main as studies_main
from tests.paths import ROOT

#: a heading_knots run small enough for a test (one tolerance, two knot counts, QP only)
SMALL = ["--tols", "0.35", "--knots", "10", "15", "--methods", "qp"]
#: the wall-clock fields of heading_knots' JSON: measured times, never equal between two runs
WALL_TIMES = {"time", "time_s", "time_norm"}


def _numbers(path: Path):
    """The JSON at ``path`` without its wall-clock fields."""

    def strip(obj):
        if isinstance(obj, dict):
            return {k: strip(v) for k, v in obj.items() if k not in WALL_TIMES}
        if isinstance(obj, list):
            return [strip(v) for v in obj]
        return obj

    return strip(json.loads(path.read_text()))


def _heading_knots(out: Path, trajectories: int, *extra: str) -> int:
    return studies_main(["run", "heading_knots", "--trajectories", str(trajectories), *SMALL,
                         "--out", str(out), *extra])


def test_heading_knots_writes_the_same_json_serially_and_on_two_ray_workers(tmp_path):
    pytest.importorskip("ray")
    assert _heading_knots(tmp_path / "serial", 3) == 0
    # the Ray run resumes a one-trajectory serial checkpoint: the other two go to two workers
    assert _heading_knots(tmp_path / "ray", 1) == 0
    assert _heading_knots(tmp_path / "ray", 3, "--resume", "--workers", "2") == 0
    for name in ("runs.json", "summary.json"):
        assert _numbers(tmp_path / "ray" / name) == _numbers(tmp_path / "serial" / name), name
    runs = json.loads((tmp_path / "ray" / "runs.json").read_text())["runs"]
    assert list(runs) == ["0", "1", "2"]


def test_resume_runs_only_the_missing_trajectories(tmp_path, monkeypatch):
    import studies.heading_knots as hk

    assert _heading_knots(tmp_path, 2) == 0
    first = json.loads((tmp_path / "runs.json").read_text())["runs"]
    ran = []
    real = hk.trajectory

    def counted(index, *args):
        ran.append(index)
        return real(index, *args)

    monkeypatch.setattr(hk, "trajectory", counted)
    assert _heading_knots(tmp_path, 3, "--resume") == 0
    assert ran == [2]
    again = json.loads((tmp_path / "runs.json").read_text())["runs"]
    assert {k: again[k] for k in first} == first  # the finished ones kept as they were


def test_a_checkpoint_of_the_older_list_format_resumes(tmp_path):
    """Checkpoints written before the runs were keyed by index (a list) still resume."""
    import studies.heading_knots as hk

    assert hk.load_runs({"runs": [["a"], ["b"]]}) == {0: ["a"], 1: ["b"]}
    assert hk.load_runs({"runs": {"1": ["b"], "0": ["a"]}}) == {0: ["a"], 1: ["b"]}


def die_once(marker: str, value: int) -> int:
    """Kill this worker process the first time (no marker file yet), then return ``value``."""
    if not os.path.exists(marker):
        Path(marker).write_text("died")
        os._exit(1)
    return value * 10


def test_a_task_whose_worker_dies_is_rerun_and_its_result_kept_once(tmp_path):
    pytest.importorskip("ray")
    marker = str(tmp_path / "died")
    (tmp_path / "there").write_text("")
    tasks = {"crash": (marker, 1), "fine": (str(tmp_path / "there"), 2)}
    results = list(map_tasks(die_once, tasks, workers=2, progress=False))
    assert sorted(results) == [("crash", 10), ("fine", 20)]
    assert Path(marker).read_text() == "died"  # the first try did die


def test_serial_map_does_not_import_ray(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # any `import ray` now fails
    assert list(map_tasks(divmod, {1: (7, 2), 0: (9, 4)}, progress=False)) == [(1, (3, 1)),
                                                                                  (0, (2, 1))]


def test_more_workers_without_ray_name_the_extra(monkeypatch, capsys, tmp_path):
    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(ImportError, match=r"pip install -e '\.\[cluster\]'"):
        map_tasks(divmod, {0: (7, 2)}, workers=2)  # at the call, before any result is asked for
    with pytest.raises(ImportError, match="cluster"):
        check_workers(1, address="auto")
    assert _heading_knots(tmp_path, 1, "--workers", "2") == 1
    err = capsys.readouterr().err
    assert "pip install -e '.[cluster]'" in err and "--workers 1" in err
    assert not (tmp_path / "runs.json").exists()  # refused before any work


@pytest.mark.parametrize("workers", [0, -2, 1.5, True, "2"])
def test_a_bad_worker_count_is_refused(workers):
    with pytest.raises(ValueError, match="workers must be an integer >= 1"):
        check_workers(workers)


def test_the_runner_knows_every_study_and_shows_a_serial_ones_reason_and_options(capsys):
    studies = {p.stem for p in (ROOT / "studies").glob("*.py")} - {
        "__init__", "__main__"}
    from studies.__main__ import STUDIES

    assert set(STUDIES) == studies
    with pytest.raises(SystemExit) as exc:
        studies_main(["run", "ch5_examples", "--workers", "2", "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "serial: four short, different examples" in out and "5.2.2 single gate" in out
