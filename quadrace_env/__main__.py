"""Command line: ``python -m quadrace_env demo [--out DIR]``.

``demo`` flies the thesis vehicle open loop for each layout: 1 s of hover, a +0.5 N-per-rotor
collective step, then a roll-moment step; it prints the measured response next to the closed
forms and saves ``DIR/step_response.png`` and ``DIR/step_response.json`` (each replaced
atomically).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from quadrace_env.cli import ArgumentParser, output_dir_for, report_errors
from quadrace_env.dynamics import hover_state, rollout
from quadrace_env.io import atomic_path, atomic_write_json, check_output_dir
from quadrace_env.vehicle import LAYOUT_NAMES, load_vehicle

#: the files ``demo`` writes in its output folder
OUTPUTS = ("step_response.png", "step_response.json")


def _step_response(layout: str, dt: float = 1e-3) -> dict:
    v = load_vehicle(layout)
    hover = v.hover_thrust
    climb = np.full(4, hover + 0.5)
    roll_moment = 0.02  # N m
    roll = v.rotor_thrusts([4 * hover, roll_moment, 0.0, 0.0])

    def control(t: float, state) -> np.ndarray:
        if t < 1.0:
            return np.full(4, hover)
        if t < 2.0:
            return climb
        return roll

    out = rollout(hover_state(vehicle=v), control, vehicle=v, dt=dt, steps=int(round(2.5 / dt)))
    s = out.states
    i1, i2 = int(round(1.0 / dt)), int(round(2.0 / dt))
    az = (s.vel[i2, 2] - s.vel[i1, 2]) / 1.0
    roll_acc = (s.omega[-1, 0] - s.omega[i2, 0]) / 0.5
    return {
        "layout": layout,
        "hover_thrust_N": hover,
        "hover_fraction_of_max": v.hover_fraction,
        "hover_drift_m": float(np.abs(s.pos[: i1 + 1]).max()),
        "climb_acc_mps2": float(az),
        "climb_acc_closed_form": float(v.gravity - 4 * (hover + 0.5) / v.mass),
        "roll_acc_radps2": float(roll_acc),
        "roll_acc_closed_form": roll_moment / float(v.inertia[0, 0]),
        "_log": out,
    }


def _plot(results: list[dict], path: Path) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:  # pragma: no cover - matplotlib is a runtime dependency
        raise SystemExit("the demo picture needs matplotlib: pip install matplotlib") from exc
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for r in results:
        log = r["_log"]
        axes[0].plot(log.t, -log.states.pos[:, 2], label=r["layout"])
        axes[1].plot(log.t, np.rad2deg(log.states.omega[:, 0]), label=r["layout"])
    log = results[0]["_log"]
    for i in range(4):
        axes[2].step(log.t[:-1], log.commands[:, i], where="post", label=f"rotor {i + 1}")
    axes[0].set(xlabel="t [s]", ylabel="altitude -x3 [m]", title="hover, then collective step")
    axes[1].set(xlabel="t [s]", ylabel="roll rate [deg/s]", title="roll-moment step at 2 s")
    axes[2].set(xlabel="t [s]", ylabel="thrust [N]", title=f"rotor thrusts ({results[0]['layout']})")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


def demo(out_dir: Path) -> int:
    """Run the step-response demo for every layout and save the picture."""
    out_dir = check_output_dir(out_dir, option="out_dir", files=OUTPUTS)  # before the work
    t0 = time.perf_counter()
    results = [_step_response(name) for name in LAYOUT_NAMES]
    print("QuadRace demo: thesis vehicle, open-loop hover and step responses (RK4, dt = 1 ms)")
    header = f"{'layout':<10}{'hover N':>9}{'hover %max':>11}{'drift m':>10}"
    header += f"{'climb a':>10}{'closed':>9}{'roll acc':>10}{'closed':>9}"
    print(header)
    for r in results:
        print(
            f"{r['layout']:<10}{r['hover_thrust_N']:>9.4f}{100 * r['hover_fraction_of_max']:>10.1f}%"
            f"{r['hover_drift_m']:>10.1e}{r['climb_acc_mps2']:>10.4f}{r['climb_acc_closed_form']:>9.4f}"
            f"{r['roll_acc_radps2']:>10.4f}{r['roll_acc_closed_form']:>9.4f}"
        )
    picture = out_dir / "step_response.png"
    _plot(results, picture)
    summary = [{k: v for k, v in r.items() if not k.startswith("_")} for r in results]
    atomic_write_json(out_dir / "step_response.json", summary)
    print(f"saved {picture} and {out_dir / 'step_response.json'} in {time.perf_counter() - t0:.1f} s")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point."""
    parser = ArgumentParser(prog="python -m quadrace_env", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    p_demo = sub.add_parser("demo", help="hover-and-step response of the thesis vehicle")
    p_demo.add_argument("--out", type=output_dir_for(*OUTPUTS), default="outputs/demo",
                        help="output folder")
    args = parser.parse_args(argv)
    if args.command == "demo":
        return report_errors("demo", demo, args.out)  # a full disk: one line, no traceback
    return 2  # pragma: no cover


if __name__ == "__main__":
    sys.exit(main())
