"""Reachable sets of the sub-Riemannian curves (thesis 3.4): Monte Carlo, 1000 curves each.

Single velocity (3.4.1): ``c = 1``, ``nu_1 = 1`` m/s, ``T = 1`` s and ``mu_3(0), mu_5(0),
mu_6(0)`` uniform in ``(0, 1), (0, c), (0, c)`` (bounds 3.71). Multiple velocities (3.4.2):
``c = c_3 = 1``, ``m = 2``, ``m_3 = 1``, unit speed, ``nu_3`` in ``(0, 1)`` (3.72), ``mu_1(0)`` by
3.73, ``mu_2(0)`` by 3.74, ``mu_4`` in ``(0, c)`` (3.75), ``mu_5(0)`` by 3.76. Prints the
extent of the final positions and saves ``DIR/reachable_sets.png``.

Reading: the multiple-velocity construction (3.72-3.76) is applied to the curves' momenta with
the unit-speed condition of eq. 3.69; draws whose parameters make a curve singular are redrawn.

    python studies/reachable_sets.py [--n 1000] [--seed 0] [--out outputs/studies]
"""

from __future__ import annotations

import json

import numpy as np

from planners.subriemannian import CurveError, multiple_velocity_curve, single_velocity_curve
from quadrace_env.cli import ArgumentParser, at_least, output_dir_for, report_errors
from quadrace_env.io import save_figure


def single(n: int, rng: np.random.Generator) -> np.ndarray:
    """``(n, 50, 3)`` single-velocity curves."""
    c = 1.0
    out = []
    t = np.linspace(0.0, 1.0, 50)
    while len(out) < n:
        mu3, mu5, mu6 = rng.uniform(0, 1), rng.uniform(0, c), rng.uniform(0, c)
        try:
            out.append(single_velocity_curve([mu3, mu5, mu6, 1.0], nu1=1.0, c=c).position(t))
        except CurveError:
            continue
    return np.array(out)


def multiple(n: int, rng: np.random.Generator) -> np.ndarray:
    """``(n, 50, 3)`` multiple-velocity curves at unit speed."""
    c, c3, m, m3, speed = 1.0, 1.0, 2.0, 1.0, 1.0
    out = []
    t = np.linspace(0.0, 1.0, 50)
    while len(out) < n:
        nu3 = rng.uniform(0, 1)
        mu1 = rng.uniform(0, m * np.sqrt(speed**2 - nu3**2 / m3**2))
        mu2 = m * np.sqrt(max(speed**2 - nu3**2 / m3**2 - mu1**2 / m**2, 0.0))
        mu4 = rng.uniform(0, c)
        if mu1 < 1e-9 or mu2 < 1e-9:
            continue
        mu5 = mu2 * mu4 / mu1
        try:
            cur = multiple_velocity_curve([mu2, mu4, mu5, 1.0], nu3=nu3 * m3, c=c, c3=c3, m=m,
                                          m3=m3)
        except CurveError:
            continue
        out.append(cur.position(t))
    return np.array(out)


def main(argv: list[str] | None = None) -> dict:
    """Run both Monte Carlo sets, print their extents and save the figure."""
    ap = ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=at_least(1), default=1000, help="curves per set")
    ap.add_argument("--seed", type=at_least(0), default=0)
    ap.add_argument("--out", type=output_dir_for("reachable_sets.png"), default="outputs/studies",
                    help="output folder: reachable_sets.png (replaced)")
    args = ap.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    sets = {"single": single(args.n, rng), "multiple": multiple(args.n, rng)}
    summary = {}
    for name, paths in sets.items():
        end = paths[:, -1]
        summary[name] = {"curves": len(paths), "final_min": end.min(0).round(3).tolist(),
                         "final_max": end.max(0).round(3).tolist(),
                         "max_distance": float(np.linalg.norm(end, axis=1).max())}
        print(json.dumps({name: summary[name]}))
    from quadrace_env.plotting import pyplot

    plt = pyplot()
    fig = plt.figure(figsize=(12, 5))
    for i, (name, paths) in enumerate(sets.items()):
        ax = fig.add_subplot(1, 2, i + 1, projection="3d")
        for p in paths[:: max(1, len(paths) // 300)]:
            ax.plot(p[:, 0], p[:, 1], p[:, 2], lw=0.4, alpha=0.5)
        ax.set(title=f"{name} velocity reachable set (T = 1, unit speed)", xlabel="x1^s",
               ylabel="x2^s", zlabel="x3^s")
    picture = save_figure(fig, args.out / "reachable_sets.png", dpi=100)
    plt.close(fig)
    print(f"saved {picture}")
    return summary


if __name__ == "__main__":
    raise SystemExit(report_errors("reachable_sets", lambda: main() and 0))
