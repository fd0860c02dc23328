"""``python -m train evaluate --workers`` and ``python -m train sweep``: serial == Ray, resume.

The Ray tests share one 2-CPU Ray on this machine (the killed sweep starts one more) and
skip when Ray (the ``cluster`` extra) is not installed. They live apart from
``test_train.py``, which CI runs a second time under another BLAS.
"""

from __future__ import annotations

import json

import pytest

from tests.paths import ROOT
from train.__main__ import main as train_main
from train.config import load_config


@pytest.fixture(scope="module")
def local_ray():
    """One 2-CPU Ray on this machine for the module's Ray tests (a start costs ~10 s)."""
    ray = pytest.importorskip("ray")
    pytest.importorskip("ray.tune")
    from train.sweep import init_ray

    started = init_ray(ray, 2, None)
    yield ray
    if started:
        ray.shutdown()


@pytest.fixture(scope="module")
def untrained_run(tmp_path_factory):
    """A run folder of the smoke config with an untrained policy and normaliser (no training)."""
    from train.fit import algo_class, make_venv, save_model_dir

    # one-second episodes in a bank of one wind field (the bank is most of an env's making)
    cfg = load_config("smoke").with_overrides(env_kwargs={"episode_seconds": 1.0,
                                                          "disturbance_kwargs": {"bank_size": 1}})
    run = tmp_path_factory.mktemp("runs") / "untrained"
    venv = make_venv(cfg)
    model = algo_class(cfg.algo)("MlpPolicy", venv, seed=0, device="cpu", **cfg.algo_kwargs)
    venv.reset()
    for _ in range(3):  # some normaliser statistics, so that they matter
        venv.step(venv.action_space.sample()[None].repeat(cfg.num_envs, 0))
    save_model_dir(run / "best", model, venv, {"num_timesteps": 0})
    venv.close()
    (run / "config.json").write_text(json.dumps(cfg.to_dict()))
    return run


def _evaluate(run, out, *extra: str) -> dict:
    assert train_main(["evaluate", "--run-dir", str(run), "--seeds", "1000-1001",
                       "--wind-speed", "3", "6", "--seeds-per-task", "1", "--out", str(out),
                       "--no-progress", *extra]) == 0
    return json.loads((out / "evaluation.json").read_text())


def test_evaluate_writes_the_same_json_serially_and_on_two_ray_workers(untrained_run, local_ray,
                                                                       tmp_path):
    serial = _evaluate(untrained_run, tmp_path / "serial")
    ray = _evaluate(untrained_run, tmp_path / "ray", "--workers", "2")
    assert ray == serial
    assert len(serial["policy"]["conditions"]["wind_6"]["rms_pos_error_episodes"]) == 2


# --- sweeps ------------------------------------------------------------------------------------

#: two trials of a few hundred steps (one point per learning rate, one seed), one at a time
TINY = """
config = "smoke"
search = "grid"
seeds = [0]
workers = 1
[fit]
timesteps = 512
num_envs = 2
checkpoint_every = 256
eval_every = 256
eval_seeds = [900, 901]
[algo_kwargs]
learning_rate = { grid = [1e-4, 1e-3] }
n_steps = 128
batch_size = 128
n_epochs = 1
[env_kwargs]
episode_seconds = 1.0
disturbance_kwargs = { bank_size = 1 }
"""


def _spec(tmp_path, text: str = TINY, name: str = "tiny"):
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return path


def test_the_shipped_smoke_sweep_has_four_tiny_trials():
    from train.sweep import load_spec

    spec = load_spec("smoke")
    assert len(spec.trials) >= 4 and spec.asha is not None
    assert {t.name for t in spec.trials} == {"p00-s0", "p00-s1", "p01-s0", "p01-s1"}
    assert all(t.config.timesteps <= 2048 for t in spec.trials)
    lr = {t.name: t.config.algo_kwargs["learning_rate"] for t in spec.trials}
    assert lr["p00-s1"] == 1e-4 and lr["p01-s0"] == 1e-3
    assert spec.trials[0].config.algo_kwargs["policy_kwargs"] == {"net_arch": [32, 32]}  # merged


def test_random_search_draws_the_same_points_from_its_seed(tmp_path):
    from train.sweep import load_spec

    text = TINY.replace('search = "grid"', 'search = "random"\nsamples = 3\nsearch_seed = 7')
    text = text.replace("learning_rate = { grid = [1e-4, 1e-3] }",
                        "learning_rate = { loguniform = [1e-5, 1e-3] }\n"
                        "n_epochs = { randint = [1, 3] }").replace("n_epochs = 1\n", "")
    a, b = load_spec(_spec(tmp_path, text)), load_spec(_spec(tmp_path, text, "again"))
    assert [t.params for t in a.trials] == [t.params for t in b.trials]
    assert len(a.trials) == 3 and len({t.params["algo_kwargs.learning_rate"] for t in a.trials}) == 3
    for t in a.trials:
        assert 1e-5 <= t.config.algo_kwargs["learning_rate"] <= 1e-3
        assert t.config.algo_kwargs["n_epochs"] in (1, 2, 3)


@pytest.mark.parametrize("change, message", [
    (("seeds = [0]", "seeds = [0, 0]"), r"seeds: .*distinct integers >= 0; give the training"),
    (('search = "grid"', 'search = "bayes"'), r"search: 'bayes' is not a search; give 'grid'"),
    (("{ grid = [1e-4, 1e-3] }", "{ uniform = [1e-4, 1e-3] }"),
     r"\[algo_kwargs\] learning_rate: 'uniform' is a random-search form .*search = 'random'"),
    (("{ grid = [1e-4, 1e-3] }", "{ grid = [] }"), r"learning_rate: grid = \[\] is not a "
                                                   r"non-empty list; give the values"),
    (("[fit]", "[fit]\nseed = 3"), r"\[fit\]: \['seed'\] cannot be set there; give only .*seeds"),
    (("n_epochs = 1", "n_epoch = 1"), r"\[algo_kwargs\]: unknown key\(s\) \['n_epoch'\]"),
    (("episode_seconds", "episode_secs"), r"\[env_kwargs\]: unknown key\(s\) \['episode_secs'\]"),
    (('config = "smoke"', 'config = "nope"'), r"config: .*not a shipped config"),
    (("workers = 1", "workers = 1\n[asha]\ngrace_period = 100000"),
     r"\[asha\] grace_period: 100000 is not an integer in \[1, timesteps = 512\]"),
    (("workers = 1", "workers = 1\nmetric = 'reward'"), r"metric: 'reward' is not a held-out"),
    (("workers = 1", "worker = 1"), r"unknown field\(s\) \['worker'\]; allowed: config"),
])
def test_bad_specs_name_the_field_and_the_fix(tmp_path, capsys, change, message):
    from train.sweep import SweepError, load_spec

    path = _spec(tmp_path, TINY.replace(*change))
    with pytest.raises(SweepError, match=message):
        load_spec(path)
    assert train_main(["sweep", "--spec", str(path), "--out", str(tmp_path / "out")]) == 1
    err = capsys.readouterr().err
    assert err.startswith("sweep failed: ") and "Traceback" not in err
    assert not (tmp_path / "out").exists()  # checked before any folder is made


def test_sweep_without_ray_names_the_cluster_extra(tmp_path, monkeypatch, capsys):
    import builtins

    real = builtins.__import__

    def no_ray(name, *args, **kwargs):
        if name == "ray" or name.startswith("ray."):
            raise ImportError("No module named 'ray'")
        return real(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_ray)
    assert train_main(["sweep", "--spec", str(_spec(tmp_path)), "--out", str(tmp_path / "o")]) == 1
    assert "pip install -e '.[cluster]'" in capsys.readouterr().err


def _history(run) -> list:
    return [h["resumed_from_step"] for h in json.loads((run / "meta.json").read_text())["history"]]


@pytest.mark.slow
def test_a_killed_sweep_resumes_without_rerunning_finished_trials(tmp_path, local_ray):
    """A sweep driver killed (SIGKILL) after its first trial: --resume runs only the rest.

    The killed driver starts a Ray of its own; the resume runs on the module's.
    """
    import os
    import signal
    import subprocess
    import sys
    import time

    spec, out = _spec(tmp_path), tmp_path / "sweep"
    root = ROOT
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(root),
                                                                    os.environ.get("PYTHONPATH")])))
    proc = subprocess.Popen([sys.executable, "-m", "train", "sweep", "--spec", str(spec), "--out",
                             str(out)], cwd=root, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    first, second = out / "trials" / "p00-s0", out / "trials" / "p01-s0"
    try:
        deadline = time.monotonic() + 240
        while not ((first / "final" / "model.zip").is_file()
                   and ((second / "checkpoints" / "latest.json").is_file()
                        or proc.poll() is not None)):
            assert time.monotonic() < deadline and proc.poll() in (None, 0), "the sweep stalled"
            time.sleep(0.05)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the driver and the Ray it started
        proc.wait()
    finished = (first / "metrics.json").read_text()
    assert train_main(["sweep", "--spec", str(spec), "--out", str(out), "--resume"]) == 0
    assert (first / "metrics.json").read_text() == finished and _history(first) == [None]
    assert _history(second) in ([None], [None, 256])  # resumed from its checkpoint, if it had one
    summary = json.loads((out / "summary.json").read_text())
    assert [(r["trial"], r["status"], r["timesteps"]) for r in summary["trials"]] == [
        ("p00-s0", "finished", 512), ("p01-s0", "finished", 512)]
    assert summary["best_point"]["median_final"] == max(
        r["final"] for r in summary["trials"])  # mode = max (episode_reward)
    for name in ("summary.md", "summary.png"):
        assert (out / name).stat().st_size > 0
    # a trial is an ordinary run folder of train fit, with the numbers of a serial fit
    from train.config import TrainConfig
    from train.fit import fit, load_run

    cfg, model, _ = load_run(second, which="final")
    assert cfg.algo_kwargs["learning_rate"] == 1e-3 and model.num_timesteps == 512
    cfg = TrainConfig.from_dict(json.loads((first / "config.json").read_text()))
    serial = fit(cfg, tmp_path / "serial", progress_bar=False)["learning_curve"]
    on_ray = json.loads(finished)["learning_curve"]
    assert [{k: v for k, v in r.items() if k != "wall_s"} for r in serial] == \
        [{k: v for k, v in r.items() if k != "wall_s"} for r in on_ray]


def test_a_used_folder_or_another_spec_is_refused_before_ray_starts(tmp_path, capsys):
    spec, out = _spec(tmp_path), tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine\n")
    assert train_main(["sweep", "--spec", str(spec), "--out", str(out)]) == 1
    assert "is not empty; pass --resume" in capsys.readouterr().err
    assert train_main(["sweep", "--spec", str(spec), "--out", str(out), "--resume"]) == 1
    assert "no sweep.json, so there is no sweep to resume" in capsys.readouterr().err
    (out / "sweep.json").write_text(json.dumps({"trials": []}))
    assert train_main(["sweep", "--spec", str(spec), "--out", str(out), "--resume"]) == 1
    assert "the spec changed since the sweep started" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt", "sweep.json"]
