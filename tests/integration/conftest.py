"""The ``files`` fixture of the hostile-input suites: named bad paths the cases use."""

from __future__ import annotations

import json

import pytest

from tests.integration.hostile import HOP_TOML, flip, run_meta, trajectory_npz
from train.config import CONFIG_DIR, load_config


@pytest.fixture
def files(tmp_path):
    """Named paths the argv templates use: ``{dir}``, ``{file}``, ``{trunc}``, ..."""
    good = trajectory_npz(tmp_path / "good.npz")
    raw = good.read_bytes()
    (tmp_path / "trunc.npz").write_bytes(raw[: len(raw) // 2])
    (tmp_path / "flip.npz").write_bytes(flip(raw, len(raw) // 3))
    (tmp_path / "empty.npz").write_bytes(b"")
    (tmp_path / "text.npz").write_text("not an archive\n")
    (tmp_path / "a_dir").mkdir()
    (tmp_path / "a_file").write_text("x")
    (tmp_path / "garbage.toml").write_bytes(b"\x00\xff\xfe not toml")
    smoke = (CONFIG_DIR / "smoke.toml").read_text()
    (tmp_path / "env_typo.toml").write_text(smoke.replace("[env_kwargs]\n",
                                                          "[env_kwargs]\nbogus_kwarg = 1\n"))
    (tmp_path / "algo_typo.toml").write_text(smoke.replace("n_steps = 256", "n_step = 256"))
    (tmp_path / "no_env.toml").write_text(smoke.replace('env = "quadrace/Track-v0"',
                                                        'env = "quadrace/Nope-v9"'))
    (tmp_path / "nogates.toml").write_text(
        'name = "nogates"\ngates = []\n[start]\nposition = [0.0, 0.0, 0.0]\n'
        '[finish]\nposition = [0.0, 2.0, -1.0]\n')
    (tmp_path / "far.toml").write_text(  # loads (finite numbers), refused by the envs
        'name = "far"\n[start]\nposition = [0.0, 0.0, 0.0]\n[finish]\nposition = [0.0, 2.0, '
        '-1.0]\n[[gates]]\nposition = [1e300, 0.0, 0.0]\ninner_radius = 0.35\n'
        'outer_radius = 1.0\nlength = 0.5\n')
    # run folders: not a run (a stray file; another tool's or a corrupt meta.json), a run
    for name, meta in (("stray_dir", None), ("foreign_meta", '{"tool": "other"}\n'),
                       ("corrupt_meta", '{"schema": "quadr'), ("a_run", json.dumps(run_meta()))):
        (tmp_path / name).mkdir()
        (tmp_path / name / ("notes.txt" if meta is None else "meta.json")).write_text(meta or "x")
    (tmp_path / "a_run" / "config.json").write_text(json.dumps(load_config("smoke").to_dict()))
    # a folder where every file a command writes in its output folder is a folder instead
    for name in ("step_response.png", "track_env.png", "flight.png", "reproduce.json",
                 "plan.npz", "evaluation.json", "runs.json", "reachable_sets.png", "policy.pt",
                 "reproducibility.json"):
        (tmp_path / "blocked" / name).mkdir(parents=True)
    # study outputs: an earlier run's checkpoint, a corrupt one, one of another shape
    for name, text in (("a_study", json.dumps({"config": {}, "runs": {}})),
                       ("corrupt_study", '{"config": '), ("list_study", "[]")):
        (tmp_path / name).mkdir()
        (tmp_path / name / "runs.json").write_text(text)
    (tmp_path / "a_study" / "policy.pt").write_text("an earlier policy")
    (tmp_path / "list_study" / "reproducibility.json").write_text("[]")
    (tmp_path / "plans.json").write_text(json.dumps({"rows": [{"heading": "velocity",
                                                               "scale": 1.0}]}))
    (tmp_path / "bad_rows.json").write_text(json.dumps({"rows": 5}))
    (tmp_path / "grid.json").write_text(json.dumps({"config": {}, "rows": {}}))
    (tmp_path / "run_eval_file").mkdir()  # train evaluate's default output is a file there
    (tmp_path / "run_eval_file" / "config.json").write_text((tmp_path / "a_run" / "config.json")
                                                            .read_text())
    (tmp_path / "run_eval_file" / "evaluation").write_text("x")
    (tmp_path / "hop.toml").write_text(HOP_TOML)
    return {p.stem if p.is_file() else p.name: str(p) for p in tmp_path.iterdir()} | {
        "tmp": str(tmp_path), "dir": str(tmp_path / "a_dir"), "file": str(tmp_path / "a_file"),
        "missing": str(tmp_path / "missing.npz")}


