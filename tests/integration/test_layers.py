"""The layering: import-linter's contracts (pyproject.toml) hold, and no import cycles inside a
package, lazy (function-level) imports included."""

import ast
import os
import tomllib

import numpy as np
import pytest

from tests.paths import ROOT


def import_graph(package: str) -> dict[str, set[str]]:
    """Module -> the modules of the same package it imports, anywhere in its source."""
    graph = {}
    for path in sorted((ROOT / package).rglob("*.py")):
        parts = path.relative_to(ROOT).with_suffix("").parts
        module = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        deps = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            else:
                continue
            deps |= {n for n in names if n.startswith(package + ".") and n != module}
        graph[module] = deps
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle of ``graph`` (as a path that returns to its start), or None."""
    state: dict[str, int] = {}

    def visit(node: str, path: list[str]) -> list[str] | None:
        state[node] = 1
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            if nxt not in state and (found := visit(nxt, path + [nxt])):
                return found
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node, [node])):
            return found
    return None


def test_the_cycle_finder_finds_a_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


@pytest.mark.parametrize("package", ["planners", "quadrace_env", "train"])
def test_no_import_cycle(package):
    cycle = find_cycle(import_graph(package))
    assert cycle is None, " -> ".join(cycle)


def test_import_linter_contracts_are_kept(tmp_path):
    """Imports point down (train, envs, planners | controllers, core) and the core imports
    nothing above it; a broken contract prints the offending import chain."""
    from importlinter.cli import lint_imports

    cwd = os.getcwd()
    try:
        os.chdir(ROOT)  # the packages are found from the repository root
        code = lint_imports(config_filename=str(ROOT / "pyproject.toml"),
                            cache_dir=str(tmp_path), no_logo=True)
    finally:
        os.chdir(cwd)
    assert code == 0, "an import-linter contract is broken (run: .venv/bin/lint-imports)"


def test_the_core_contract_lists_every_core_module():
    """A new core module is checked too: the forbidden contract names them all."""
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]
    (core,) = [c for c in config["contracts"] if c.get("id") == "core"]
    found = {f"quadrace_env.{p.stem}" for p in (ROOT / "quadrace_env").glob("*.py")
             if p.stem != "__init__"}
    found |= {f"quadrace_env.{p.name}" for p in (ROOT / "quadrace_env").iterdir()
              if (p / "__init__.py").exists() and p.name != "envs"}
    assert set(core["source_modules"]) == found


def test_the_reference_planner_is_reached_by_its_named_entry_point():
    """controllers evaluate's reference comes through the core's extension point, not an import."""
    from planners.cache import cached_plan
    from planners.planner import PlanOptions
    from quadrace_env.registration import planned_reference

    got = planned_reference("thesis-8.1")  # the shipped reference: no planning here
    want = cached_plan("thesis-8.1", PlanOptions())
    assert got.duration == want.duration
    np.testing.assert_array_equal(got.evaluate(np.linspace(0, got.duration, 7)).pos,
                                  want.evaluate(np.linspace(0, want.duration, 7)).pos)


def test_no_registered_planner_is_a_clear_error(monkeypatch):
    from importlib import metadata

    from quadrace_env import registration

    monkeypatch.setattr(metadata, "entry_points", lambda group: [])
    with pytest.raises(ValueError, match="no reference planner is installed"):
        registration.planned_reference("thesis-8.1")
    group = registration.REFERENCE_PLANNERS
    broken = metadata.EntryPoint("broken", "planners.nowhere:plan", group)
    monkeypatch.setattr(metadata, "entry_points", lambda group: [broken])
    with pytest.warns(UserWarning, match="not registered"), \
            pytest.raises(ValueError, match="'broken'.*cannot be loaded"):
        registration.planned_reference("thesis-8.1")
    # another package's planner, first by name, does not displace the toolkit's own
    own = metadata.EntryPoint("planners", registration.OWN_PLANNER, group)
    other = metadata.EntryPoint("aaa", "planners.nowhere:plan", group)
    monkeypatch.setattr(metadata, "entry_points", lambda group: [other, own])
    assert registration.planned_reference("thesis-8.1").duration > 0
