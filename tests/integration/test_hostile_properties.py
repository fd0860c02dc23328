"""Hostile input, generated: course files, env kwargs and actions from hypothesis strategies.

Each generated input must end in a valid result or a clear error — a ``CourseError``,
``ValueError`` or ``TypeError`` whose message names the field, kwarg or argument at fault —
never another exception type, a non-finite observation or reward, or a hang (each example runs
under a deadline, :func:`_deadline`). The strategies mix valid values with the hostile ones of
tests/integration/test_hostile_library.py (wrong types, NaN, infinities, 1e300, negative counts,
unknown keys, truncated or garbled TOML), so the valid paths are exercised as well as the errors.

Kept fast: few examples, derandomised (the same examples on every run, no example database),
no planning (Track-v0 only on shipped courses whose references ship).
"""

from __future__ import annotations

import math
import re
import signal
from contextlib import contextmanager
from functools import cache

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

import quadrace_env  # noqa: F401  (registers the ids)
from quadrace_env.course import Course, CourseError, load_course
from quadrace_env.envs.base import ResetNeededError

#: the exceptions a clear error may be (CourseError and EnvKwargError are ValueErrors)
CLEAR = (ValueError, TypeError)
#: seconds one example may take before it counts as a hang
DEADLINE_S = 60

FAST = settings(max_examples=30, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


@contextmanager
def _deadline(seconds: float = DEADLINE_S):
    """Fail (``TimeoutError``) instead of hanging when the block runs over ``seconds``."""

    def expired(signum, frame):
        raise TimeoutError(f"no result after {seconds} s: a hang")

    previous = signal.signal(signal.SIGALRM, expired)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def _check_outputs(env, obs, reward) -> None:
    """Finite observations inside the observation space, finite rewards."""
    space = getattr(env, "single_observation_space", env.observation_space)
    obs = np.asarray(obs)
    assert np.all(np.isfinite(obs)), obs
    assert np.all(np.isfinite(np.asarray(reward, dtype=float))), reward
    assert np.all(obs >= space.low) and np.all(obs <= space.high)


def _fly(env, seed: int, steps: int) -> None:
    """Reset and fly ``steps`` seeded actions from the action space, checking every output."""
    obs, _ = env.reset(seed=seed)
    _check_outputs(env, obs, 0.0)
    env.action_space.seed(seed)
    for _ in range(steps):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        _check_outputs(env, obs, reward)
        if np.any(terminated) and isinstance(info.get("error"), str):
            assert info["error"].startswith("non-finite"), info["error"]
        if not hasattr(env, "num_envs") and (terminated or truncated):
            obs, _ = env.reset(seed=seed + 1)
            _check_outputs(env, obs, 0.0)


# ------------------------------------------------------------------------------------------
# course files
# ------------------------------------------------------------------------------------------
def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):  # a TOML basic string; \uXXXX for what must be escaped
        return '"' + "".join(f"\\u{ord(c):04x}" if c in '"\\' or ord(c) < 0x20 or ord(c) == 0x7f
                             else c for c in v) + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return "{ " + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + " }"


def _toml_key(k: str) -> str:
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else _toml_value(k)


def to_toml(data: dict) -> str:
    """TOML text of a course table (tables and arrays of tables where the values allow)."""
    top, sections = [], []
    for key, value in data.items():
        if isinstance(value, dict):
            sections.append(f"[{_toml_key(key)}]")
            sections += [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in value.items()]
        elif isinstance(value, list) and value and all(isinstance(x, dict) for x in value):
            for item in value:
                sections.append(f"[[{_toml_key(key)}]]")
                sections += [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in item.items()]
        else:
            top.append(f"{_toml_key(key)} = {_toml_value(value)}")
    return "\n".join(top + sections) + "\n"


finite = st.floats(-50.0, 50.0, allow_nan=False)
vec3 = st.lists(finite, min_size=3, max_size=3)
free_vec3 = st.lists(st.one_of(finite, st.just(math.nan)), min_size=3, max_size=3)


@st.composite
def boundaries(draw) -> dict:
    table = {"position": draw(vec3)}
    for key in draw(st.lists(st.sampled_from(["velocity", "acceleration", "jerk", "snap"]),
                             unique=True, max_size=2)):
        table[key] = draw(free_vec3)
    return table


@st.composite
def gates(draw) -> dict:
    inner = draw(st.floats(0.05, 2.0))
    return {"position": draw(vec3), "euler_deg": draw(st.lists(st.floats(-360.0, 360.0),
                                                                 min_size=3, max_size=3)),
            "inner_radius": inner, "outer_radius": inner + draw(st.floats(0.01, 2.0)),
            "length": draw(st.floats(0.05, 2.0))}


@st.composite
def courses(draw) -> dict:
    data = {"name": draw(st.text(max_size=12)), "start": draw(boundaries()),
            "finish": draw(boundaries()), "gates": draw(st.lists(gates(), min_size=1,
                                                                 max_size=4))}
    if draw(st.booleans()):
        data["obstacles"] = [{"centre": draw(vec3), "radius": draw(st.floats(0.05, 3.0))}
                             for _ in range(draw(st.integers(1, 2)))]
    return data


#: values put where a course field was: wrong types, non-finite and absurd numbers, bad shapes
hostile_values = st.one_of(
    st.sampled_from([0, -1, 0.0, -0.5, 1e300, -1e300, math.nan, math.inf, -math.inf, True, "",
                     "1.0", "x", [], [1.0, 2.0], [1.0, 2.0, 3.0, 4.0], ["1", "2", "3"],
                     [[1.0, 2.0, 3.0]], {}, {"x": 1.0}, 10**18]),
    st.floats(), st.integers(), st.text(max_size=5),
    st.lists(st.one_of(st.floats(), st.integers(), st.booleans()), max_size=4))


def _paths(data: dict) -> list[tuple]:
    """Every field of a course table, as key paths: ("gates", 1, "length"), ("start",), ..."""
    out = []
    for key, value in data.items():
        out.append((key,))
        if isinstance(value, dict):
            out += [(key, k) for k in value]
        elif isinstance(value, list) and all(isinstance(x, dict) for x in value):
            for i, item in enumerate(value):
                out.append((key, i))
                out += [(key, i, k) for k in item]
    return out


def _where(path: tuple) -> str:
    """How an error message names the field at ``path``: ``gates[1]``, ``start``, ``name``."""
    if len(path) >= 2 and isinstance(path[1], int):
        return f"{path[0]}[{path[1]}]"
    return str(path[0])


@st.composite
def course_files(draw) -> tuple[bytes, str | None]:
    """``(file content, the name an error must give or None)`` of a course, maybe broken."""
    data = draw(courses())
    how = draw(st.sampled_from(["valid", "delete", "replace", "unknown-key", "truncate",
                                "insert", "bad-utf8"]))
    where = None
    if how in ("delete", "replace", "unknown-key"):
        path = draw(st.sampled_from(_paths(data)))
        parent = data
        for key in path[:-1]:
            parent = parent[key]
        where = _where(path)
        if how == "delete":
            del parent[path[-1]]
        elif how == "replace":
            parent[path[-1]] = draw(hostile_values)
        else:
            target = parent[path[-1]] if isinstance(parent[path[-1]], dict) else parent
            key = draw(st.from_regex(r"[a-z_]{1,8}", fullmatch=True).filter(
                lambda k: k not in target))
            target[key] = 1.0
            where = key
    text = to_toml(data).encode()
    if how == "truncate":
        text = text[: draw(st.integers(0, len(text)))]
    elif how == "insert":
        at = draw(st.integers(0, len(text)))
        text = text[:at] + draw(st.text(min_size=1, max_size=4)).encode() + text[at:]
    elif how == "bad-utf8":
        at = draw(st.integers(0, len(text)))
        text = text[:at] + b"\xff\xfe" + text[at:]
    return text, where


@FAST
@given(course_files(), st.integers(0, 2**31 - 1))
def test_a_course_file_loads_or_names_its_fault_and_races_finitely(tmp_path_factory, case, seed):
    text, where = case
    path = tmp_path_factory.mktemp("course") / "c.toml"
    path.write_bytes(text)
    with _deadline():
        try:
            course = load_course(path)
        except CourseError as exc:  # anything else fails the test
            msg = str(exc)
            assert str(path) in msg, msg  # the file ...
            if where is not None and "not valid TOML" not in msg:
                assert where in msg, (where, msg)  # ... and the field
            return
        assert isinstance(course, Course)
        for g in course.gates:
            assert 0 < g.inner_radius < g.outer_radius and g.length > 0
            assert np.all(np.isfinite(g.position)) and np.all(np.isfinite(g.rotation))
        try:
            env = gym.make("quadrace/Race-v0", course=str(path), episode_seconds=0.2)
        except CLEAR as exc:  # no gates, or beyond the course bound
            assert re.search(r"course|gates|position|centre", str(exc)), str(exc)
            return
        _fly(env, seed, steps=20)


# ------------------------------------------------------------------------------------------
# environment kwargs
# ------------------------------------------------------------------------------------------
numbers = st.one_of(
    st.sampled_from([0, -1, 1, 0.5, 1e-300, 1e300, math.nan, math.inf, True, "1.0", "x", None,
                     [1.0], {}]),
    st.floats(), st.integers(-10, 10**6))
probability = st.one_of(st.floats(0.0, 1.0), numbers)
rates = st.one_of(st.sampled_from([50, 100, 200, 250, 500, 1000, 7, 1e-300, 2e4, 1e308,
                                   math.nan, "100", None]), numbers)
steps_counts = st.sampled_from([None, 1, 5, 0, -1, 2.5, "3", True, 10**18])
randomization = st.sampled_from([None, {}, {"mass": [0.9, 1.1]}, {"thrust_max": [0.95, 1.0]},
                                 {"mass": 5}, {"mass": [2.0, 1.0]}, {"bogus": [1, 2]},
                                 {"wind_speed": [1.0, 2.0]}, {"mass": [1e-300, 1e-300]}, 5, "x"])
disturbance_kwargs = st.sampled_from([None, {}, {"amplitude": 1.0}, {"bogus": 1},
                                      {"amplitude": "x"}, {"amplitude": math.nan}, 5, [1]])
COMMON = {
    "layout": st.sampled_from(["standard", "cross", "h-shape", "H-shape", "", 3, None]),
    "disturbance": st.sampled_from(["none", "square", "sine", "wind", "gust", None, 1]),
    "wind_speed": numbers,
    "disturbance_kwargs": disturbance_kwargs,
    "control_hz": rates,
    "sim_hz": rates,
    "max_episode_steps": steps_counts,
    "domain_randomization": randomization,
    "bounds_margin": numbers,
    "start_noise": numbers,
    # (a non-string is refused by the env too, but gym.make itself fails on it first: its
    # AttributeError is Gymnasium's, before the environment is made)
    "render_mode": st.sampled_from([None, "rgb_array", "bogus"]),
}
RACE = COMMON | {
    "course": st.sampled_from(["thesis-8.1", "thesis-5.2-single-gate", "nope", "", "a/b.toml",
                               5]),
    "action_mode": st.sampled_from(["rotor_thrusts", "ctbr", "acceleration", "bogus", 1]),
    "episode_seconds": numbers,
    **{f"{k}_weight": numbers for k in ("progress", "gate", "crash", "rate", "time")},
    **{k: numbers for k in ("finish_radius", "start_speed", "max_body_rate", "rate_gain",
                            "max_accel", "thrust_share", "target_offset", "approach_distance",
                            "approach_radius")},
    "random_start": probability,
    "replay_start": probability,
    "replay_capacity": st.sampled_from([1, 256, 0, -3, 2.0, True, 10**9, "8"]),
    "acceleration_clip": st.sampled_from(["vertical_first", "direction", "bogus"]),
    "miss_terminates": st.sampled_from([True, False, 1, "yes", None]),
}
#: Track-v0 on shipped courses with a shipped fixed-heading reference for every layout: no plan
TRACK = COMMON | {
    "course": st.sampled_from(["thesis-6.2", "thesis-5.2-single-gate"]),
    "heading": st.sampled_from(["fixed", "bogus", 3]),
    "base_controller": st.sampled_from(["se3", "leso", "none", "pid", 0]),
    "residual_mode": st.sampled_from(["wrench", "force", "bogus"]),
    "residual_scale": st.sampled_from([None, [1.0, 0.1, 0.1, 0.01], [1.0, 2.0], [-1, 0, 0, 0],
                                       "x", [math.nan] * 4, 5]),
    "episode_seconds": st.one_of(st.sampled_from([None, 0.05, 0.001, -1.0, "x", 1e300]),
                                 numbers),
    **{f"{k}_weight": numbers for k in ("position", "velocity", "attitude", "rate", "effort",
                                        "crash")},
    "max_position_error": numbers,
}


def kwarg_sets(table: dict, most: int) -> st.SearchStrategy[dict]:
    return st.lists(st.sampled_from(sorted(table)), min_size=1, max_size=most,
                    unique=True).flatmap(
        lambda keys: st.fixed_dictionaries({k: table[k] for k in keys}))


def _make_or_name(env_id: str, kwargs: dict, num_envs: int | None):
    """The env, or None after checking that the error is clear and names a given kwarg."""
    try:
        if num_envs is None:
            return gym.make(env_id, **kwargs)
        return gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="vector_entry_point",
                            **kwargs)
    except CLEAR as exc:
        msg = str(exc)
        assert any(k in msg for k in kwargs), f"{type(exc).__name__}: {msg} names none of {kwargs}"
        return None


@FAST
@given(kwarg_sets(RACE, 3), st.sampled_from([None, 2]), st.integers(0, 2**31 - 1))
# what longer runs of this test found (each was a raw error, a hang or a silent result)
@example({"start_noise": "x"}, None, 0)  # float()'s error, without the kwarg's name
@example({"target_offset": None}, None, 0)
@example({"wind_speed": True}, None, 0)  # taken as 1 m/s
@example({"disturbance_kwargs": 5}, None, 0)  # "'int' object is not iterable"
@example({"disturbance": "sine", "disturbance_kwargs": {"amplitude": "x"}}, None, 0)
@example({"sim_hz": 1e308}, None, 0)  # 1e306 physics steps in one step(): a hang
@example({"control_hz": 2.225073858507e-311}, None, 0)  # an OverflowError
@example({"replay_capacity": 10**9}, None, 0)  # a MemoryError (40 TB of buffers)
@example({"start_noise": 10056.0, "start_speed": 0}, 2, 0)  # starts outside the obs space
def test_race_kwargs_build_a_finite_env_or_name_the_kwarg(kwargs, num_envs, seed):
    kwargs.setdefault("episode_seconds", 0.2)
    with _deadline():
        env = _make_or_name("quadrace/Race-v0", kwargs, num_envs)
        if env is not None:
            _fly(env, seed, steps=10)


@settings(FAST, max_examples=8)
@given(kwarg_sets(TRACK, 3), st.integers(0, 2**31 - 1))
@example({"residual_scale": "x"}, 0)  # float()'s error, without the kwarg's name
@example({"control_hz": 2.225073858507e-311}, 0)  # an OverflowError
@example({"bounds_margin": 1e300}, 0)  # a vehicle that never leaves the box, nor the space
def test_track_kwargs_build_a_finite_env_or_name_the_kwarg(kwargs, seed):
    kwargs.setdefault("course", "thesis-5.2-single-gate")
    with _deadline():
        env = _make_or_name("quadrace/Track-v0", kwargs, None)
        if env is not None:
            _fly(env, seed, steps=5)


# ------------------------------------------------------------------------------------------
# actions
# ------------------------------------------------------------------------------------------
@cache
def _env(env_id: str, vector: bool):
    kw = {"course": "thesis-6.2"} if env_id.endswith("Track-v0") else {}
    if vector:
        return gym.make_vec(env_id, num_envs=2, vectorization_mode="vector_entry_point", **kw)
    return gym.make(env_id, **kw)


element = st.one_of(st.floats(-1.0, 1.0), st.floats(), st.integers(-2, 2),
                    st.sampled_from([math.nan, math.inf, 1 + 0.5j, 0.5j, "0.5", "x", True, None,
                                     [0.1], {}]))


def actions(shape: tuple[int, ...]) -> st.SearchStrategy:
    """Arrays and lists of the right and wrong shapes, of numbers and of other things."""
    n = int(np.prod(shape))
    good = st.lists(st.floats(-1.0, 1.0, width=32), min_size=n, max_size=n).map(
        lambda v: np.array(v, dtype=np.float32).reshape(shape))
    mixed = st.lists(element, min_size=n, max_size=n).map(
        lambda v: np.array(v, dtype=object).reshape(shape).tolist())
    typed = st.tuples(st.sampled_from([np.float64, np.float16, np.int64, np.uint8, np.bool_,
                                       np.complex128, np.str_, object]),
                      st.lists(st.floats(-1.0, 1.0), min_size=n, max_size=n)).map(
        lambda t: np.array(t[1]).astype(t[0]).reshape(shape))
    odd = st.one_of(st.lists(st.floats(-1.0, 1.0), max_size=9).filter(lambda v: len(v) != n),
                    st.sampled_from([None, "abcd", 0.5, {}, (), np.zeros(shape + (1,))]))
    return st.one_of(good, mixed, typed, odd)


@pytest.mark.parametrize("env_id", ["quadrace/Race-v0", "quadrace/Track-v0"],
                         ids=["race", "track"])
@pytest.mark.parametrize("vector", [False, True], ids=["single", "vector"])
@settings(FAST, max_examples=40)
@given(data=st.data())
def test_an_action_is_flown_finitely_or_refused_naming_it(env_id, vector, data):
    env = _env(env_id, vector)
    shape = env.action_space.shape
    with _deadline():
        env.reset(seed=data.draw(st.integers(0, 2**31 - 1), label="seed"))
        core = env.unwrapped.core if not vector else env.core
        for _ in range(3):
            action = data.draw(actions(shape), label="action")
            before = core.sim.steps.copy()
            try:
                obs, reward, terminated, truncated, _ = env.step(action)
            except ResetNeededError:
                env.reset()
                continue
            except CLEAR as exc:
                assert "action" in str(exc), str(exc)
                np.testing.assert_array_equal(core.sim.steps, before)  # nothing was flown
                continue
            a = np.asarray(action)
            assert a.dtype.kind in "iuf" and a.shape == shape  # only real numbers are flown
            assert np.all(np.isfinite(a)) and np.all(np.abs(a) <= 1.0 + 1e-6)
            _check_outputs(env, obs, reward)
            if not vector and (terminated or truncated):
                env.reset()
