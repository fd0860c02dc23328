"""Run a study, on this machine or a Ray cluster: ``python -m studies run NAME [options]``.

    python -m studies run heading_knots --workers 2 --trajectories 20
    python -m studies run heading_knots --workers 2 --trajectories 1000 --resume
    python -m studies run mapping_values --workers 8 --address auto     # a running cluster
    python -m studies run NAME --help                                   # the study's options

``--workers 1`` (the default) runs the study in this process, without Ray. ``--workers N``
starts Ray on this machine with N CPUs, unless ``--address`` names a running cluster
(``auto``, or ``HOST:PORT`` of ``ray start --head``, probed first: nothing answering there stops
the command at once), where N tasks run at once. Options after
NAME that are not ``--workers``/``--address`` go to the study. Run from the checkout's root.

Studies whose items are independent (the parallel ones below) draw each item's randomness from
its own seed, so their numbers are the same for any N; they checkpoint every finished item in
their output folder and ``--resume`` skips those, so a killed run continues. The others run
serially whatever N is, for the reason given.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from quadrace_env.cli import ArgumentParser, at_least, report_errors
from quadrace_env.distributed import check_workers

#: name -> (parallel, what is spread over the workers / why the study runs serially)
STUDIES = {
    "heading_knots": (True, "parallel over the random trajectories (thesis 5.3.4)"),
    "mapping_values": (True, "parallel over the random trajectories (thesis 6.2.4)"),
    "controller_wind": (True, "parallel over the flights (case x seed x controller)"),
    "boundary_search": (True, "parallel over the rows of the lambda(0), lambda(1) grid (6.2.2)"),
    "reachable_sets": (False, "serial: one random stream draws all curves (with redraws); split, "
                              "the curves would change"),
    "ch5_examples": (False, "serial: four short, different examples"),
    "race_dagger": (False, "serial: each DAgger iteration trains on the data of the ones before"),
    "residual_headroom": (False, "serial: a minute of flights (LESO and five PD-teacher "
                                 "settings on two courses)"),
    "yaw_authority": (False, "serial: eight plans of thesis-8.1 (heading x J_33 scale), each "
                             "resumable; not yet split over workers"),
}


def _listing() -> str:
    width = max(map(len, STUDIES))
    return "studies:\n" + "\n".join(f"  {name:<{width}}  {why}" for name, (_, why) in STUDIES.items())


def _parsers() -> tuple[ArgumentParser, ArgumentParser]:
    """The command's parser and its ``run`` subcommand's (which prints the study's help too)."""
    raw = argparse.RawDescriptionHelpFormatter
    ap = ArgumentParser(prog="python -m studies", description=__doc__, epilog=_listing(),
                        formatter_class=raw)
    sub = ap.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", add_help=False, help="run one study", epilog=_listing(),
                         description="Run study NAME; options it does not know go to the study.",
                         formatter_class=raw)
    run.add_argument("name", metavar="NAME", nargs="?", choices=list(STUDIES),
                     help="the study (one of: %(choices)s)")
    run.add_argument("--workers", type=at_least(1), default=1,
                     help="tasks at once; 1 = serially in this process without Ray (default 1)")
    run.add_argument("--address", default=None,
                     help="a running Ray cluster: 'auto' or HOST:PORT (default: start Ray here "
                          "when --workers > 1)")
    run.add_argument("-h", "--help", action="store_true",
                     help="show this help and the study's own options, then exit")
    sub.add_parser("list", help="list the studies and which run in parallel")
    return ap, run


def main(argv: list[str] | None = None) -> int:
    """Parse ``run NAME ...`` / ``list`` and run the study (see the module docstring)."""
    ap, run = _parsers()
    args, rest = ap.parse_known_args(argv)
    if args.command == "list":
        if rest:
            ap.error(f"unrecognized arguments: {' '.join(rest)}")
        print(_listing())
        return 0
    if args.name is None:
        if args.help:
            run.print_help()
            return 0
        run.error("give a study NAME (python -m studies list shows them)")
    parallel, why = STUDIES[args.name]
    if args.help:
        run.print_help()
        print(f"\n{args.name}: {why}. Its own options:\n", flush=True)
        rest = ["--help"]
    elif parallel:
        try:
            check_workers(args.workers, args.address)
        except (ImportError, ValueError, ConnectionError) as exc:  # before any work
            print(f"studies run {args.name}: {exc}", file=sys.stderr)
            return 1
    elif args.workers > 1 or args.address is not None:
        print(f"note: {args.name} runs in this process ({why}); --workers/--address not used",
              file=sys.stderr)
    module = importlib.import_module(f"studies.{args.name}")
    kwargs = {"workers": args.workers, "address": args.address} if parallel else {}
    prog, sys.argv[0] = sys.argv[0], f"python -m studies run {args.name}"  # the study's usage line
    try:
        status = report_errors(f"studies run {args.name}", lambda: module.main(rest, **kwargs))
    finally:
        sys.argv[0] = prog
    return status if isinstance(status, int) else 0


if __name__ == "__main__":
    raise SystemExit(main())
