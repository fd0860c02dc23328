"""Do the thesis rows plan the same under other BLAS kernels and thread counts?

Run: ``python benchmarks/bench_reproducibility.py [--quick] [--jobs 2] [--rows ...]
[--kernels ...] [--threads 1 2] [--out outputs/repro]`` (``make repro``).

Each row is planned in a fresh subprocess for every ``OPENBLAS_CORETYPE`` (the kernels this
machine's OpenBLAS accepts on x86-64: a kernel counts when threadpoolctl reports it back, so
an unsupported or unknown name, which OpenBLAS silently replaces, is left out) times every
``OPENBLAS_NUM_THREADS``; those stand in for other CPUs. Per row it prints the laps, their
spread ``(max - min) / min`` against the goal of 0.5 %, and the 1 kHz re-check of each plan
(rotor thrusts within the limits, every gate passed, no collision). A converged optimum does not
move with round-off; one that moves shows an optimiser that stopped early. Results go to
``OUT/reproducibility.json``, rewritten after every plan, so ``--resume`` goes on where a killed
run stopped; ``--worker`` is the subprocess's entry (one row, one JSON line).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path

from planners.reproduce import STAGES_6_2, TABLE_8_2
from quadrace_env.cli import (
    ArgumentParser,
    at_least,
    output_dir_for,
    output_file,
    positive_float,
    report_errors,
)
from quadrace_env.io import atomic_write_json, read_json

GOAL = 0.005  # largest spread of a row's laps

#: row -> (course, PlanOptions kwargs, thesis lap s): Table 8.2's rows and Table 6.2's three
#: mapping methods, each with the toolkit's default pipeline (``thesis: True`` would select
#: :meth:`PlanOptions.thesis`'s penalty cost instead)
ROWS = {
    **{f"8.1-fixed-{lay}": ("thesis-8.1", {"layout": lay}, TABLE_8_2[(lay, "fixed")])
       for lay in ("standard", "cross", "h-shape")},
    "8.1-optimised-standard": ("thesis-8.1", {"heading": "optimised"},
                               TABLE_8_2[("standard", "optimised")]),
    "8.1-velocity-standard": ("thesis-8.1", {"heading": "velocity"},
                              TABLE_8_2[("standard", "velocity")]),
    **{f"6.2-{m}": ("thesis-6.2", {"method": m}, STAGES_6_2[m][-1])
       for m in ("bspline", "polynomial", "heuristic")},
}

#: OpenBLAS's x86-64 core names (DYNAMIC_ARCH); the ones this machine accepts are probed
CANDIDATES = ("Haswell", "Sandybridge", "Prescott", "Core2", "Penryn", "Dunnington", "Nehalem",
              "Atom", "Opteron", "Barcelona", "Bobcat", "Bulldozer", "Piledriver", "Steamroller",
              "Excavator", "Zen", "SkylakeX", "CooperLake", "SapphireRapids", "Nano")
QUICK_KERNELS = ("Haswell", "Sandybridge", "Prescott")


def _env(kernel: str, threads: int) -> dict:
    env = dict(os.environ)
    env.pop("OPENBLAS_L2_SIZE", None)
    env.update(OPENBLAS_CORETYPE=kernel, OPENBLAS_NUM_THREADS=str(threads),
               PYTHONHASHSEED="0")
    return env


def accepted_kernels(candidates=CANDIDATES) -> dict[str, str]:
    """Candidate name -> the kernel numpy's OpenBLAS runs for it, one name per distinct kernel.

    A name counts when a matrix product runs under it (an instruction set this CPU lacks
    crashes) and its kernel is not one an earlier name already gave (OpenBLAS maps unknown or
    older names onto the kernels it was built with, e.g. Prescott and Core2 onto Katmai).
    """
    code = ("import numpy, threadpoolctl; numpy.ones((64, 64)) @ numpy.ones((64, 64)); "
            "print(','.join(str(i.get('architecture')) for i in threadpoolctl.threadpool_info() "
            "if i.get('internal_api') == 'openblas'))")
    out: dict[str, str] = {}
    for name in candidates:
        try:
            p = subprocess.run([sys.executable, "-c", code], env=_env(name, 1), text=True,
                               capture_output=True, timeout=60)
        except subprocess.TimeoutExpired:
            continue
        archs = sorted({a for a in p.stdout.strip().split(",") if a})
        kernel = "+".join(archs)
        if p.returncode == 0 and archs and kernel not in out.values():
            out[name] = kernel
    return out


def worker(row: str) -> dict:
    """Plan one row here (the parent set the BLAS environment) and re-check it at 1 kHz."""
    import numpy as np
    from threadpoolctl import threadpool_info

    from planners.errors import PlannerError
    from planners.planner import PlanOptions, plan
    from planners.references import check_reference
    from quadrace_env.course import load_course

    course_name, kw, _ = ROWS[row]
    kw = dict(kw)
    options = PlanOptions.thesis(**{k: v for k, v in kw.items() if k != "thesis"}) \
        if kw.pop("thesis", False) else PlanOptions(**kw)
    course = load_course(course_name)
    blas = sorted({f"{i.get('architecture')}/{i.get('num_threads')}" for i in threadpool_info()
                   if i.get("internal_api") == "openblas"})
    t0 = time.perf_counter()
    try:
        result = plan(course, options)
    except PlannerError as exc:
        return {"row": row, "ok": False, "error": str(exc), "blas": blas}
    check = check_reference(result.trajectory, course)
    return {"row": row, "ok": True, "lap_time": result.lap_time,
            "wall_time": time.perf_counter() - t0, "check": check, "blas": blas,
            "stages": [[s.name, s.lap_time, s.message] for s in result.stages],
            "max_thrust": float(np.nanmax(result.check.thrusts))}


def _run(row: str, kernel: str, threads: int, timeout: float) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", row]
    try:
        p = subprocess.run(cmd, env=_env(kernel, threads), text=True, capture_output=True,
                           timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"row": row, "ok": False, "error": f"timed out after {timeout:.0f} s"}
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("{")]
    if p.returncode != 0 or not lines:
        tail = (p.stderr.strip().splitlines() or ["no output"])[-1]
        return {"row": row, "ok": False, "error": f"exit {p.returncode}: {tail}"}
    return json.loads(lines[-1])


BEGIN, END = "<!-- bench_reproducibility: begin -->", "<!-- bench_reproducibility: end -->"


def _update_docs(path: Path, table: str) -> None:
    """Replace the marked section of ``path`` (appended when absent) with ``table``."""
    from quadrace_env.io import atomic_write_bytes

    text = path.read_text() if path.is_file() else "# Measured results\n"
    block = f"{BEGIN}\n{table}\n{END}"
    if BEGIN in text and END in text:
        text = text[:text.index(BEGIN)] + block + text[text.index(END) + len(END):]
    else:
        text = text.rstrip("\n") + "\n\n## Reproducibility (`make repro`)\n\n" + block + "\n"
    atomic_write_bytes(path, text.encode())


def main(argv: list[str] | None = None) -> int:
    ap = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--rows", nargs="+", default=list(ROWS), choices=list(ROWS))
    ap.add_argument("--kernels", nargs="+", default=None,
                    help="OPENBLAS_CORETYPE values (default: every one this machine accepts)")
    ap.add_argument("--threads", nargs="+", type=at_least(1), default=[1, 2])
    ap.add_argument("--quick", action="store_true",
                    help=f"kernels {', '.join(QUICK_KERNELS)} only (those accepted)")
    ap.add_argument("--jobs", type=at_least(1), default=2, help="subprocesses at once")
    ap.add_argument("--timeout", type=positive_float, default=900.0, help="per plan, s")
    ap.add_argument("--out", type=output_dir_for("reproducibility.json"), default="outputs/repro",
                    help="folder of reproducibility.json (replaced; --resume keeps its plans)")
    ap.add_argument("--resume", action="store_true",
                    help="keep the finished plans of OUT/reproducibility.json, run the rest")
    ap.add_argument("--update-docs", type=output_file(".md file"), default=None, metavar="FILE",
                    help="write the table into FILE's marked section (docs/results.md)")
    args = ap.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(args.worker)))
        return 0
    out = args.out
    saved = out / "reproducibility.json"
    if args.update_docs is not None and args.update_docs.exists():
        try:  # read now, not after the hours of planning
            args.update_docs.read_text()
        except (OSError, UnicodeDecodeError) as exc:
            ap.error(f"--update-docs {args.update_docs}: cannot be read as text ({exc})")
    if saved.exists() and not args.resume:  # make repro starts afresh: say so before the work
        print(f"note: {saved} (an earlier run) is replaced as the plans finish; --resume keeps "
              "its finished plans", flush=True)
    earlier_runs: dict = {}
    if args.resume and saved.is_file():  # keep the finished plans of an earlier run
        earlier = read_json(saved)
        earlier_runs = earlier.get("runs") if isinstance(earlier, dict) else None
        if not isinstance(earlier_runs, dict):
            raise ValueError(f"{saved}: not a reproducibility.json (no 'runs' table); choose "
                             "another --out, or start afresh without --resume")
    accepted = accepted_kernels(args.kernels or (QUICK_KERNELS if args.quick else CANDIDATES))
    kernels = list(accepted)
    if not kernels:
        print("no requested OPENBLAS_CORETYPE is accepted here", file=sys.stderr)
        return 1
    configs = [(k, t) for k in kernels for t in args.threads]
    print("kernels accepted here (OPENBLAS_CORETYPE -> kernel run): "
          + ", ".join(f"{k} -> {v}" for k, v in accepted.items()) + f"; threads {args.threads}; "
          f"{len(args.rows)} rows x {len(configs)} configurations, {args.jobs} at once",
          flush=True)

    results: dict = {row: {} for row in args.rows}
    for row, runs in earlier_runs.items():
        if row in results and isinstance(runs, dict):
            results[row] = {c: r for c, r in runs.items() if isinstance(r, dict) and r.get("ok")}
    tasks = [(row, k, t) for row in args.rows for k, t in configs
             if f"{k}/{t}" not in results[row]]
    print(f"{len(tasks)} plans to run ({sum(map(len, results.values()))} kept)", flush=True)
    t0 = time.perf_counter()
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        futures = {pool.submit(_run, row, k, t, args.timeout): (row, k, t) for row, k, t in tasks}
        for n, fut in enumerate(as_completed(futures), 1):
            row, k, t = futures[fut]
            r = fut.result()
            results[row][f"{k}/{t}"] = r
            atomic_write_json(saved, {"kernels": accepted, "threads": args.threads, "goal": GOAL,
                                      "runs": results})  # a checkpoint: --resume goes on
            lap = f"{r['lap_time']:.4f} s" if r.get("ok") else f"FAILED ({r.get('error')})"
            print(f"[{n}/{len(tasks)}] {row} {k}/{t}: {lap} "
                  f"({time.perf_counter() - t0:.0f} s)", flush=True)
    print(f"\n{'row':<24}{'thesis':>8}{'min s':>10}{'max s':>10}{'spread':>9}{'goal':>6}"
          f"{'re-check':>10}  laps by kernel/threads")
    md = ["| row | thesis s | min s | max s | spread | <= 0.5 % | 1 kHz re-check | laps by "
          "kernel/threads |", "|---|---|---|---|---|---|---|---|"]
    summary = {}
    for row in args.rows:
        runs = results[row]
        laps = {c: r["lap_time"] for c, r in runs.items() if r.get("ok")}
        failed = [c for c, r in runs.items() if not r.get("ok")]
        checks = all(r["check"]["passed"] for r in runs.values() if r.get("ok"))
        if laps:
            lo, hi = min(laps.values()), max(laps.values())
            spread = (hi - lo) / lo
        else:
            lo = hi = spread = float("nan")
        ok = bool(laps) and not failed and spread <= GOAL
        summary[row] = {"thesis": ROWS[row][2], "min": lo, "max": hi, "spread": spread,
                        "meets_goal": ok, "recheck_passed": checks and not failed,
                        "failed": failed, "laps": laps}
        detail = ", ".join(f"{c} {v:.3f}" for c, v in laps.items())
        if failed:
            detail += f"; failed: {', '.join(failed)}"
        print(f"{row:<24}{ROWS[row][2]:>8.2f}{lo:>10.4f}{hi:>10.4f}{100 * spread:>8.2f}%"
              f"{'ok' if ok else 'NO':>6}{'passed' if checks and not failed else 'FAILED':>10}"
              f"  {detail}")
        md.append(f"| {row} | {ROWS[row][2]:.2f} | {lo:.4f} | {hi:.4f} | {100 * spread:.3f} % | "
                  f"{'yes' if ok else 'no'} | {'passed' if checks and not failed else 'FAILED'} "
                  f"| {detail} |")
    met = sum(s["meets_goal"] for s in summary.values())
    print(f"\n{met}/{len(summary)} rows within the {100 * GOAL:.1f} % goal; "
          f"{time.perf_counter() - t0:.0f} s")
    atomic_write_json(saved,
                      {"kernels": accepted, "threads": args.threads, "goal": GOAL,
                       "summary": summary, "runs": results})
    print(f"wrote {saved}")
    if args.update_docs:
        header = ("Kernels (OPENBLAS_CORETYPE -> kernel): "
                  + ", ".join(f"{k} -> {v}" for k, v in accepted.items())
                  + f"; OPENBLAS_NUM_THREADS {args.threads}; {met}/{len(summary)} rows within "
                  f"{100 * GOAL:.1f} %.")
        _update_docs(Path(args.update_docs), "\n".join([header, "", *md]))
        print(f"updated {args.update_docs}")
    return 0


if __name__ == "__main__":
    sys.exit(report_errors("bench_reproducibility", main))
