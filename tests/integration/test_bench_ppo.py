"""Smoke tests of ``benchmarks/bench_ppo.py`` (a script of a folder that is not a package)."""

import importlib.util
import json
import re

import pytest

from tests.paths import ROOT


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_ppo", ROOT / "benchmarks" / "bench_ppo.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("loop", ["sb3", "lean"])
def test_a_tiny_run_splits_its_wall_time_into_shares(bench, tmp_path, loop):
    import torch

    threads = torch.get_num_threads()
    out = bench.main(["--loop", loop, "--sizes", "8", "--n-steps", "8", "--iterations", "1",
                      "--envs", "Race-v0",
                      "--batch-size", "32", "--epochs", "1", "--net-arch", "16",
                      "--threads", "1", "--json", str(tmp_path / "ppo.json")])
    assert torch.get_num_threads() == threads  # the process's setting is put back
    (row,) = out["rows"]
    assert row["steps"] == 8 * 8 and row["steps_per_s"] > 0
    assert row["of_goal"] == pytest.approx(row["steps_per_s"] / bench.GOAL)
    shares = row["shares"]
    assert set(shares) == {"env", "policy", "update", "other"}
    assert sum(shares.values()) == pytest.approx(1.0)
    # "other" is the remainder: no phase is counted twice, so none is negative
    assert all(0.0 < shares[k] < 1.0 for k in ("env", "policy", "update"))
    assert shares["other"] >= 0.0
    assert sum(row["env_layers"].values()) == pytest.approx(shares["env"])
    assert out["machine"]["torch_threads"] == 1
    assert out["settings"]["net_arch"] == {"pi": [16], "vf": [16]}
    assert json.loads((tmp_path / "ppo.json").read_text())["rows"][0]["steps"] == 64


@pytest.mark.parametrize("argv, message", [
    (["--sizes", "0"], r"argument --sizes: must be an integer >= 1 \(got 0\)"),
    (["--iterations", "two"], r"argument --iterations: must be an integer >= 1 \(got 'two'\)"),
    (["--envs", "Nope-v0"], r"argument --envs: invalid choice: 'Nope-v0'"),
    (["--json", "{dir}"], r"argument --json: .* is a directory; give a \.json file path"),
])
def test_a_bad_option_is_one_clear_line_naming_it(bench, argv, message, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:  # argparse's error: status 2, no traceback
        bench.main([a.format(dir=tmp_path) for a in argv])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert re.search(message, err), err
