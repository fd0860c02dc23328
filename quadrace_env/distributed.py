"""Map a function over independent tasks: serially in-process, or on Ray (local or a cluster).

The studies' Monte Carlo loops (and anything else that loops over independent items) call
:func:`map_tasks`, which yields ``(task_id, result)`` pairs as tasks finish:

* ``workers=1`` and no ``address``: a plain loop in this process; Ray is not imported, so the
  core has no hard Ray dependency.
* ``workers=N > 1``: Ray, started embedded on this machine (``ray.init(address="local",
  num_cpus=N)``) and shut down afterwards.
* ``address="auto"`` or ``"HOST:PORT"``: an existing Ray cluster (``ray start --head``), with at
  most ``workers`` tasks running at once; the toolkit's packages are shipped to it
  (``runtime_env`` ``py_modules``), so the nodes need only its dependencies installed.
  ``HOST:PORT`` (and Ray Client's ``ray://HOST[:PORT]``) is probed first, a TCP connection
  within :data:`ADDRESS_TIMEOUT_S`, so that no cluster there is a ``ConnectionError`` at once
  rather than minutes of Ray's connection retries; ``auto`` is left to Ray (the cluster this
  node belongs to: ``RAY_ADDRESS``, else the latest ``ray start`` here).

Why the results are the same for any worker count: every task draws its randomness from its
own arguments (a seed) and runs with one BLAS thread (:mod:`threadpoolctl`) here as on a worker
(a multi-threaded BLAS sums in an order set by its thread count). A task whose worker dies is
re-run by Ray (``max_retries``); one that raises is not retried, its error is raised here.
Each result is yielded once, under its task id, so a caller that stores results by id (a
study's checkpoint) neither loses nor duplicates one.

Example:
    >>> from quadrace_env.distributed import map_tasks
    >>> sorted(map_tasks(pow, {"a": (2, 3), "b": (3, 2)}, progress=False))
    [('a', 8), ('b', 9)]
"""

from __future__ import annotations

import importlib.util
import os
import re
import socket
import sysconfig
from collections.abc import Callable, Hashable, Iterator, Mapping
from functools import partial
from pathlib import Path
from typing import Any

from tqdm import tqdm

__all__ = ["CLUSTER_EXTRA", "ADDRESS_TIMEOUT_S", "map_tasks", "check_workers",
           "check_address", "require_ray", "ray_runtime_env"]

#: how to install Ray, named in the error raised without it
CLUSTER_EXTRA = "pip install -e '.[cluster]'"

#: how long (seconds) :func:`check_address` waits for a TCP connection to a cluster's HOST:PORT;
#: a head node on a network answers in milliseconds
ADDRESS_TIMEOUT_S = 5.0

#: the port of Ray Client (``ray://HOST``) when the address names none
RAY_CLIENT_PORT = 10001


#: the toolkit's own packages, shipped to a cluster given by address (with the task's package)
_SHIPPED = ("quadrace_env", "planners", "controllers")


def check_workers(workers: int, address: str | None = None, *,
                  timeout: float = ADDRESS_TIMEOUT_S) -> None:
    """Check a worker count and cluster address; import Ray when they need it.

    A ``HOST:PORT`` address is probed (:func:`check_address`, at most ``timeout`` seconds).

    Raises:
        ValueError: ``workers`` is not an integer >= 1, or ``address`` is an empty string or
            not ``HOST:PORT`` (a port from 1 to 65535).
        ImportError: Ray is needed (``workers > 1`` or an ``address``) but not installed.
        ConnectionError: nothing answers at ``address`` (its message says how to start Ray).
    """
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be an integer >= 1 (got {workers!r})")
    if address is not None and (not isinstance(address, str) or not address.strip()):
        raise ValueError(f"address must be 'auto' or 'HOST:PORT' (got {address!r}); leave it out "
                         "to start Ray on this machine")
    if workers > 1 or address is not None:
        require_ray()
    if address is not None:
        check_address(address, timeout=timeout)


#: HOST (a name, IPv4, or ``[IPv6]``) and an optional ``:PORT``, as Ray writes addresses
_HOST_PORT = re.compile(r"(?P<host>\[[0-9A-Fa-f:.]+\]|[^\s:/\[\]]+)(?::(?P<port>\d+))?")


def _host_port(address: str) -> tuple[str, int] | None:
    """``(HOST, PORT)`` of ``HOST:PORT``, ``[IPv6]:PORT`` or ``ray://HOST[:PORT]``.

    ``None`` for what Ray resolves itself: ``auto``, ``local`` and other client schemes
    (``NAME://...``).

    Raises:
        ValueError: not one of those forms, or the port is not an integer from 1 to 65535.
    """
    text = address.strip()
    if text in ("auto", "local") or ("://" in text and not text.startswith("ray://")):
        return None
    client = text.startswith("ray://")
    match = _HOST_PORT.fullmatch(text.removeprefix("ray://").rstrip("/"))
    port = None if match is None else match["port"] or (str(RAY_CLIENT_PORT) if client else None)
    if port is None or not 1 <= int(port) <= 65535:
        raise ValueError(f"--address must be 'auto' or HOST:PORT with a port from 1 to 65535, "
                         f"as `ray start --head` prints it (got {address!r}); or leave --address "
                         "out to start Ray on this machine")
    return match["host"].strip("[]"), int(port)


def check_address(address: str, *, timeout: float = ADDRESS_TIMEOUT_S) -> None:
    """Check that something answers at a cluster's ``HOST:PORT`` before Ray connects to it.

    ``ray.init`` retries a dead address for minutes and may end without a clear error; a TCP
    connection to the head's port (its GCS, or Ray Client's for ``ray://``) tried for at most
    ``timeout`` seconds tells at once. ``auto`` and ``local`` are Ray's to resolve and are not
    probed (``auto`` finds the cluster this node belongs to, or Ray says there is none).

    Raises:
        ValueError: ``address`` is not ``HOST:PORT`` (see :func:`_host_port`).
        ConnectionError: the host is unknown, or nothing accepts a connection at the port
            within ``timeout``; the message names ``--address`` and how to start a cluster.

    Example:
        >>> check_address("auto")  # Ray's to resolve: nothing probed
        >>> check_address("127.0.0.1")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: --address must be 'auto' or HOST:PORT with a port from 1 to 65535, ...
    """
    parsed = _host_port(address)
    if parsed is None:
        return
    host, port = parsed
    if address.strip().startswith("ray://"):
        start = f"`ray start --head --ray-client-server-port={port}`"
    else:
        start = (f"`ray start --head --port={port}` (other nodes join with `ray start "
                 f"--address={address.strip()}`)")
    fix = f"start one there with {start}, or leave --address out to start Ray on this machine"
    try:
        socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except OSError as exc:  # socket.gaierror: no such host
        raise ConnectionError(f"--address {address}: unknown host {host!r} "
                              f"({exc.strerror or exc}); give the head node's name or IP, "
                              f"or leave --address out to start Ray on this machine") from None
    try:
        with socket.create_connection((host, port), timeout=timeout):
            pass
    except OSError as exc:  # refused, unreachable, or no answer within the timeout
        cause = (f"no answer within {timeout:g} s" if isinstance(exc, TimeoutError)
                 else exc.strerror or str(exc) or type(exc).__name__)
        raise ConnectionError(f"--address {address}: no Ray cluster answers there ({cause}); "
                              f"{fix}") from None


def require_ray():
    """Import and return the ``ray`` module, or say how to install it (the ``cluster`` extra)."""
    try:
        import ray
    except ImportError as exc:
        raise ImportError(f"running on more than one worker (or on a cluster) needs Ray, the "
                          f"optional 'cluster' extra: {CLUSTER_EXTRA}; or run with --workers 1 "
                          f"(serially, no Ray)") from exc
    return ray


def map_tasks(fn: Callable[..., Any], tasks: Mapping[Hashable, tuple], *, workers: int = 1,
              address: str | None = None, desc: str = "tasks", done: int = 0,
              max_retries: int = 3, progress: bool = True) -> Iterator[tuple[Hashable, Any]]:
    """Yield ``(task_id, fn(*args))`` for every ``task_id, args`` in ``tasks``, as each finishes.

    Serial (``workers=1``, no ``address``) results come in the order of ``tasks``; Ray's in
    the order they finish. A tqdm bar counts them (``done`` finished before, as on a resume).

    Args:
        fn: a module-level function (Ray workers import it by name) or a ``functools.partial``
            of one; it must draw its randomness from its arguments.
        tasks: task id -> positional arguments of ``fn``; the ids key the results.
        workers: how many tasks run at once; 1 runs them in this process without Ray.
        address: ``"auto"`` or ``"HOST:PORT"`` of a running Ray cluster; ``None`` starts Ray on
            this machine with ``num_cpus=workers`` when ``workers > 1``.
        desc: the progress bar's label.
        done: items finished before this call, counted in the bar's total.
        max_retries: how often Ray re-runs a task whose worker died (not one that raised).
        progress: show the progress bar.

    Raises:
        ValueError: a bad ``workers`` or ``address`` (see :func:`check_workers`).
        ImportError: Ray is needed but not installed (the message names the extra).
        ConnectionError: no Ray cluster at ``address`` (probed here for ``HOST:PORT``; for
            ``auto``, when the first result is asked for).
    """
    check_workers(workers, address)  # here, not at the first result: a bad call fails at once
    return _results(fn, tasks, workers, address, desc, done, max_retries, progress)


def _results(fn, tasks, workers, address, desc, done, max_retries, progress):
    """The generator behind :func:`map_tasks` (its arguments already checked)."""
    if not tasks:
        return
    bar = tqdm(total=done + len(tasks), initial=done, desc=desc, disable=not progress)
    try:
        if workers == 1 and address is None:
            for key, args in tasks.items():
                result = _call(fn, *args)
                bar.update(1)
                yield key, result
        else:
            yield from _map_ray(fn, tasks, workers, address, max_retries, bar)
    finally:
        bar.close()


def _call(fn: Callable[..., Any], *args):
    """Run one task with one BLAS thread (on a Ray worker ``fn`` comes via the object store)."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        return fn(*args)


def _package_of(fn: Callable[..., Any]) -> str | None:
    """The name of the top-level package that defines ``fn`` (``partial`` unwrapped)."""
    while isinstance(fn, partial):
        fn = fn.func
    name = getattr(fn, "__module__", None) or "__main__"
    return None if name == "__main__" else name.split(".")[0]


def _package_dir(name: str) -> Path | None:
    """The folder of package ``name`` (found without importing it), or ``None``."""
    spec = importlib.util.find_spec(name)
    if spec is None or not spec.submodule_search_locations:
        return None
    return Path(next(iter(spec.submodule_search_locations))).resolve()


def _installed(folder: Path) -> bool:
    """Whether ``folder`` lies in the standard library or an installed-packages folder."""
    roots = {Path(sysconfig.get_path(k)).resolve() for k in ("stdlib", "platstdlib", "purelib",
                                                              "platlib")}
    return any(folder.is_relative_to(r) for r in roots)


def ray_runtime_env(fn: Callable[..., Any], address: str | None) -> dict:
    """What the workers need to import ``fn``'s package and the toolkit's by name.

    ``fn``'s package counts only when it is local code (``studies``, ``tests``), not the
    standard library or an installed package, which every node imports by itself. Embedded,
    the workers share this machine's files: the folders above the local packages go on their
    ``PYTHONPATH`` (Ray itself adds only the driver's current folder). On a cluster the toolkit's
    packages and ``fn``'s are uploaded (``py_modules``, about 1 MB of source and data), so every
    node runs the driver's code rather than whatever version it has installed.
    """
    own = [d for d in map(_package_dir, _SHIPPED) if d is not None]
    name = _package_of(fn)
    top = _package_dir(name) if name and name not in _SHIPPED else None
    if top is not None and _installed(top):
        top = None
    dirs = own + ([top] if top is not None else [])
    if address is None:
        paths = [str(d.parent) for d in dirs if not _installed(d)]
        paths += [q for q in [os.environ.get("PYTHONPATH")] if q]
        return {"env_vars": {"PYTHONPATH": os.pathsep.join(dict.fromkeys(paths))}} if paths else {}
    return {"py_modules": [str(d) for d in dirs], "excludes": ["__pycache__", "*.pyc"]}


def _map_ray(fn, tasks, workers, address, max_retries, bar):
    """:func:`map_tasks` on Ray: at most ``workers`` tasks in flight, each result got once."""
    ray = require_ray()
    started = not ray.is_initialized()
    if started:
        if address is None:
            ray.init(address="local", num_cpus=workers, include_dashboard=False,
                     logging_level="WARNING", runtime_env=ray_runtime_env(fn, None))
        else:
            try:
                ray.init(address=address, logging_level="WARNING",
                         runtime_env=ray_runtime_env(fn, address))
            except ConnectionError as exc:  # `auto` with no cluster, say: name the option
                raise ConnectionError(f"--address {address}: {exc} Start one with `ray start "
                                      "--head`, or leave --address out to start Ray on this "
                                      "machine") from exc
    pending: dict = {}
    try:
        remote = ray.remote(num_cpus=1, max_retries=max_retries, retry_exceptions=False)(_call)
        fn_ref = ray.put(fn)
        queue = iter(tasks.items())
        for key, args in queue:
            pending[remote.remote(fn_ref, *args)] = key
            if len(pending) >= workers:
                break
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                key = pending.pop(ref)
                result = ray.get(ref)
                for next_key, args in queue:
                    pending[remote.remote(fn_ref, *args)] = next_key
                    break
                bar.update(1)
                yield key, result
    finally:
        for ref in pending:
            ray.cancel(ref)
        if started:
            ray.shutdown()
