"""The path stage: mapping values and the path's B-spline coefficients together, exact derivatives.

Beyond the thesis, whose path is fixed once the WSA has placed its waypoints. The virtual path's
coefficients (on its own knots; the two end ones are the start and the finish) and the mapping
values are the variables of one NLP, built in CasADi and solved by IPOPT with its exact
Jacobian and Hessian:

* minimise ``T = w . values`` plus a tiny snap-energy term (:data:`REGULARISATION`): a path may
  slide along itself in tau while the mapping follows, and the term picks one of those;
* every rotor thrust on the feasibility grid inside the margin-tightened limits, the speed and
  acceleration bounds, ``lambda > 0``;
* the course's start and finish derivatives, in the time domain (through the chain rule);
* each gate crossed at its waypoint parameter: in its plane, inside the opening less
  :data:`GATE_MARGIN`, within 60 degrees of ``+b_h1``, and the tube through its collision
  region (sampled around the crossing) inside the opening too; where a solution still clips a
  ring, its colliding samples are held on the side the starting path keeps (in the tube,
  beside the slab or outside the ring) and the problem solved again (cutting planes);
* each sphere kept :data:`OBSTACLE_MARGIN` clear at dense samples near it;

and where a solution violates a thrust limit between the grid's samples (on a grid of
:data:`CHECK_SAMPLES`), those samples join the grid and the problem is solved again.

The rotor thrusts and time derivatives of each sample are :func:`planners.symbolic.sample_function`
of the path's and ``lambda``'s derivatives there, both linear in the variables (B-spline bases).
The heading profile is held during the solve; a velocity or optimised one is refitted after it.
The values are then restored alone (SLSQP, exact Jacobian) until the lap passes the 1 kHz
re-check, or the new path is rejected.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
from scipy.interpolate import BSpline

from planners.clearance import GATE_MARGIN, OBSTACLE_MARGIN
from planners.context import PlanContext, check_plan
from planners.errors import require_casadi
from planners.options import StageResult, accept_tol
from planners.stages import optimise_values
from planners.symbolic import SAMPLE_ROWS, sample_function, sparse_dm
from planners.virtual import VirtualPath, gram_matrices

__all__ = ["optimise_path"]

MIN_CROSSING_COS = 0.5  # the path's direction at a gate plane within 60 degrees of +b_h1
TUBE_SAMPLES = 24  # samples of the tube through each gate's collision region
DENSE_SAMPLES = 2001  # tau samples searched for points near a sphere
CUT_ROUNDS = 3  # solves with the new path's collisions added as constraints (cutting planes)
CHECK_SAMPLES = 1601  # the finer grid whose thrust violations join the problem's grid
REGULARISATION = 1e-6  # the snap-energy term's weight, relative to the starting lap
IPOPT_TOL = 1e-6
IPOPT_ITER_FACTOR = 5  # IPOPT's iteration limit per solve: this times PlanOptions.max_iter
RESTORE_ROUNDS = 6  # values-only restores of a new path (grid, then re-check samples)
MAX_STRETCH = 1.3  # a restore that did not converge: the lap stretched by at most this
MU_INIT = 1e-2  # from a feasible start: 123 iterations on thesis-8.1, against 145 at 0.1, 133 at 1e-3
SAMPLES = 200  # the problem's grid (the restore and the 1 kHz re-check use the finer ones)


def _max_iter(ctx: PlanContext) -> int:
    return IPOPT_ITER_FACTOR * ctx.options.max_iter


def _rows(knots: np.ndarray, k: int, tau, order: int) -> np.ndarray:
    """``(len(tau), n)`` values of the ``order``-th derivative of every basis function."""
    return BSpline(knots, np.eye(len(knots) - k - 1), k)(np.asarray(tau, float), nu=order)


def _tube_tau(path: VirtualPath, gate, tau_gate: float) -> np.ndarray:
    """Parameters around ``tau_gate`` where ``path`` is within the gate's slab (plus 0.25 m)."""
    tau = np.linspace(0.0, 1.0, DENSE_SAMPLES)
    near = np.abs(gate.local(path(tau))[:, 0]) <= 0.5 * gate.length + 0.25
    lo = hi = int(np.argmin(np.abs(tau - tau_gate)))
    while lo > 0 and near[lo - 1]:
        lo -= 1
    while hi < len(tau) - 1 and near[hi + 1]:
        hi += 1
    return np.linspace(tau[max(lo - 2, 0)], tau[min(hi + 2, len(tau) - 1)], TUBE_SAMPLES)


def _sides(path: VirtualPath, gate, tau: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Samples ``tau`` by the side of ``gate``'s ring that the (collision-free) ``path`` keeps.

    In the opening's tube (radially inside the inner radius), beside the slab (``|q1| >
    length / 2``, with the side's sign) or outside the outer radius: ``{kind: (tau, sign)}``.
    The cutting planes of :func:`optimise_path` keep a new path's colliding samples there.
    """
    q = gate.local(path(tau))
    radial = np.hypot(q[:, 1], q[:, 2])
    tube = radial < gate.inner_radius
    slab = ~tube & (np.abs(q[:, 0]) > 0.5 * gate.length)
    outer = ~tube & ~slab
    return {"tube": (tau[tube], np.ones(tube.sum())), "slab": (tau[slab], np.sign(q[slab, 0])),
            "outer": (tau[outer], np.ones(outer.sum()))}


class _Problem:
    """The problem's data: its grid and bases, each gate's and sphere's samples, the start.

    ``x = (values, free coefficients by axis)``; :func:`_ipopt` builds the NLP from it.
    """

    def __init__(self, ctx: PlanContext, kind: str, values: np.ndarray, path: VirtualPath,
                 is_gate: np.ndarray, cuts: dict | None = None):
        spl = path.splines[0]
        self.ctx, self.kind = ctx, kind
        self.knots, self.k, self.c0 = spl.t, spl.k, np.array(spl.c, float)
        self.nv, self.nb = len(values), len(self.c0)
        tau = np.union1d(np.linspace(0.0, 1.0, SAMPLES), np.concatenate(
            [np.zeros(0)] + list((cuts or {}).get("grid", []))))
        self.tau, self.n = tau, len(tau)
        self.basis, self.weights = ctx.basis(kind, self.nv, tau)  # (4, N, nv), (nv,)
        self.d = np.stack([_rows(self.knots, self.k, tau, r) for r in range(1, 5)])  # (4, N, nb)
        self.heading = ctx.heading.derivatives(tau, 2)
        self.funs = sample_function(ctx.vehicle, self.n)
        lim = ctx.limits
        self.inside = (tau >= lim.interval[0]) & (tau <= lim.interval[1])
        course = ctx.course
        # per gate: the crossing's basis rows (position, velocity) and the sampled sides
        self.gates = []
        for g, (gate, tg) in enumerate(zip(course.gates, path.tau[is_gate], strict=True)):
            tube = _tube_tau(path, gate, tg)
            near = {"tube": [(tube, np.ones(len(tube)))], "slab": [], "outer": []}
            for t_cut in (cuts or {}).get(("gate", g), []):
                for kd, (t, sign) in _sides(path, gate, t_cut).items():
                    near[kd].append((t, sign))
            near = {kd: (_rows(self.knots, self.k, np.concatenate([t for t, _ in parts]), 0),
                         np.concatenate([sg for _, sg in parts]))
                    for kd, parts in near.items() if sum(len(t) for t, _ in parts)}
            self.gates.append((gate, _rows(self.knots, self.k, [tg], 0),
                               _rows(self.knots, self.k, [tg], 1), near))
        dense = np.linspace(0.0, 1.0, DENSE_SAMPLES)
        pts = path(dense)
        self.spheres = []
        for o, sph in enumerate(course.obstacles):
            near = np.linalg.norm(pts - sph.centre, axis=1) <= sph.radius + 2.0
            t = np.concatenate([dense[near]] + list((cuts or {}).get(("sphere", o), [])))
            if len(t):
                self.spheres.append((sph, _rows(self.knots, self.k, t, 0)))
        self.gram = gram_matrices(self.knots, (4,))[0]
        energy = float(np.einsum("ia,ij,ja->", self.c0, self.gram, self.c0)) or 1.0
        self.reg = REGULARISATION * float(self.weights @ values) / energy
        self.free = np.arange(1, self.nb - 1)  # the end coefficients are the end positions

    # ---- variables
    def x0(self, values: np.ndarray) -> np.ndarray:
        return np.r_[values, self.c0[self.free].T.ravel()]

    def thrust_violation(self, x: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """``(len(tau),)`` the largest rotor thrust violation (N, <= 0 inside) of ``x`` on ``tau``."""
        v, c = self.split(x)
        basis = self.ctx.basis(self.kind, self.nv, tau)[0]
        d = np.stack([_rows(self.knots, self.k, tau, r) for r in range(1, 5)])
        p = np.einsum("rnj,ja->ran", d, c).reshape(12, len(tau))
        fun = sample_function(self.ctx.vehicle, len(tau))[0]
        thr = np.asarray(fun(p, self.ctx.heading.derivatives(tau, 2),
                             np.einsum("rnj,j->rn", basis, v)))[SAMPLE_ROWS["thrusts"]]
        lim = self.ctx.limits
        viol = np.maximum(lim.thrust_min - thr.min(axis=0), thr.max(axis=0) - lim.thrust_max)
        return np.where(np.isfinite(viol), viol, np.inf)

    def split(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c = self.c0.copy()
        c[self.free] = x[self.nv:].reshape(3, -1).T
        return x[:self.nv], c


def optimise_path(ctx: PlanContext, values: np.ndarray, kind: str
                  ) -> tuple[np.ndarray, StageResult]:
    """The joint problem (module docstring) from ``values`` and ``ctx.path``.

    The result is kept when IPOPT converged, the new path passes every gate in order, clips no
    gate and enters no sphere at 4001 samples, and the lap (after the values-only restores) is
    feasible on the grid and at 1 kHz and faster; otherwise the previous path and values stay.
    The stage is converged when IPOPT and every restore report convergence.
    """
    t0 = time.perf_counter()
    ctx.stage = "path"
    n_eval0 = ctx.evaluations
    opt, course = ctx.options, ctx.course
    base_path, base_heading = ctx.path, ctx.heading
    solver = f"IPOPT tol {IPOPT_TOL:g}, exact Hessian"

    def result(vals, msg, converged):
        return vals, StageResult("path", ctx.mapping(kind, vals).duration,
                                 time.perf_counter() - t0, ctx.evaluations - n_eval0, msg,
                                 converged, solver)

    is_gate = np.array([kd == "gate" for kd in ctx.waypoints.kinds])
    if base_path.kind != "piecewise" or len(is_gate) != len(base_path.tau) or \
            is_gate.sum() != len(course.gates):
        return result(values, "skipped: the path stage needs a piecewise path with a waypoint "
                              "per gate (rejected: kept the path)", True)
    cuts: dict = {}
    dense = np.linspace(0.0, 1.0, 4001)
    check_tau = np.linspace(0.0, 1.0, CHECK_SAMPLES)
    iters = 0
    for cut in range(CUT_ROUNDS + 1):
        prob = _Problem(ctx, kind, values, base_path, is_gate, cuts)
        xs, stats = _ipopt(prob, values, ctx.deadline)
        status = str(stats["return_status"])
        iters += int(stats.get("iter_count", 0))
        converged = bool(stats["success"]) and status == "Solve_Succeeded"
        if not converged:
            break
        new_values, coefs = prob.split(xs)
        spline = BSpline(prob.knots, coefs, prob.k)
        samples = spline(dense)
        hits = np.concatenate([course.gate_collisions(samples),
                               course.obstacle_collisions(samples)], axis=1)
        # between the grid's samples the path may bend: the thrust limits on a finer grid
        over = prob.thrust_violation(xs, check_tau) > 0.0
        if not (hits.any() or over.any()) or cut == CUT_ROUNDS:
            break
        if over.any():
            cuts.setdefault("grid", []).append(check_tau[np.convolve(over, np.ones(3),
                                                                     mode="same") > 0])
        for j in np.flatnonzero(hits.any(axis=0)):  # the colliding samples and their neighbours
            key = ("gate", j) if j < len(course.gates) else ("sphere", j - len(course.gates))
            near = np.convolve(hits[:, j], np.ones(9), mode="same") > 0
            cuts.setdefault(key, []).append(dense[near])
    ctx.evaluations += iters
    solver += f", {iters} iterations ({_max_iter(ctx)} per solve)" + (f", {cut} cutting-plane rounds"
                                                                      if cut else "")
    if not converged:
        ctx.set_path(base_path, heading=base_heading)
        return result(values, f"{status} (rejected: kept the previous path)", False)
    msg = status
    path = replace(base_path, waypoints=spline(base_path.tau), splines=(spline,),
                   cost=float(np.einsum("ia,ij,ja->", coefs, gram_matrices(prob.knots, (1,))[0],
                                        coefs)))
    samples = path(dense)
    clear = not course.in_collision(samples).any()
    passes = course.passages(samples).count == len(course.gates)
    accepted = False
    if clear and passes:
        ctx.set_path(path, heading=base_heading if opt.heading == "fixed" else None)
        owned, ctx.path_owns_ends = ctx.path_owns_ends, True  # the restores keep its ends
        hold = np.zeros(prob.nv, dtype=bool)
        hold[[0, -1]] = ctx.depends_on_lambda
        m = ctx.mapping(kind, new_values)
        # the new path must pass the 1 kHz re-check too: restore the values on the grid plus
        # the re-check's violating samples (as the planner's cutting planes do), or reject it
        extra, feasible = np.zeros(0), False
        for attempt in range(RESTORE_ROUNDS + 1):
            _, bad = check_plan(ctx, m)
            grid_ok = ctx.feasibility(m).cost <= accept_tol(opt)
            if grid_ok and bad.size == 0 and (attempt or opt.heading == "fixed"):
                feasible = True
                break
            if attempt == RESTORE_ROUNDS:
                break
            extra = np.union1d(extra, bad)
            trial, restore = optimise_values(ctx, new_values, np.ones(prob.nv, dtype=bool), kind,
                                             "restore", start_any=True,
                                             tau_extra=extra if extra.size else None)
            solver += f"; restore {attempt + 1}: {restore.solver}"
            converged &= restore.converged
            if not restore.converged:
                solver += f" NOT converged ({restore.message})"
                break
            new_values = trial
            m = ctx.mapping(kind, new_values)
        if not feasible:  # the least uniform stretch (bisection) that passes both checks
            def passes_checks(scale):
                mm = ctx.mapping(kind, np.where(hold, new_values, new_values * scale))
                return ctx.feasibility(mm).cost <= accept_tol(opt) and check_plan(ctx, mm)[1].size == 0

            lo, hi = 1.0, MAX_STRETCH
            if passes_checks(hi):
                for _ in range(12):
                    mid = 0.5 * (lo + hi)
                    lo, hi = (lo, mid) if passes_checks(mid) else (mid, hi)
                new_values, feasible = np.where(hold, new_values, new_values * hi), True
                m = ctx.mapping(kind, new_values)
                solver += f"; values x{hi:.4f} (the least uniform stretch that passes)"
            else:  # say what the stretched lap still violates, and where
                mm = ctx.mapping(kind, np.where(hold, new_values, new_values * hi))
                feas, bad = check_plan(ctx, mm)
                solver += (f"; stretched x{hi:g} still over at {bad.size} re-check samples "
                           f"(tau {bad.min():.3f}-{bad.max():.3f}, worst thrust "
                           f"{feas.thrust_violation.max():+.3g} N)" if bad.size else
                           f"; stretched x{hi:g} still over the limits on the grid")
        accepted = feasible and m.duration < ctx.mapping(kind, values).duration
        msg += f" [feasible={feasible} T={m.duration:.3f}]"
    else:
        msg += f" [collision_free={clear} gates_passed={passes}]"
    if not accepted:
        ctx.set_path(base_path, heading=base_heading)
        ctx.path_owns_ends = owned if clear and passes else ctx.path_owns_ends
        return result(values, f"{msg} (rejected: kept the previous path)", converged)
    ctx.waypoints = replace(ctx.waypoints, positions=path.waypoints, path=path)
    ctx.lam = (new_values[0], new_values[-1])
    return result(new_values, msg, converged)


def _ipopt(prob: _Problem, values: np.ndarray, deadline: float) -> tuple[np.ndarray, dict]:
    """The problem in CasADi, solved by IPOPT; the solution's ``x`` and the solver's stats.

    Lifted: the per-sample path derivatives and ``lambda`` are variables tied to the
    coefficients and values by linear rows, so the Hessian is block diagonal (16 x 16 per
    sample); built on the coefficients directly, every row depended on about 30 variables and
    the exact Hessian cost 5x more to build and to evaluate.
    """
    ca = require_casadi()
    lim, course, n = prob.ctx.limits, prob.ctx.course, prob.n
    nx = len(prob.x0(values))
    x = ca.SX.sym("x", nx)
    v = x[:prob.nv]
    cf = ca.reshape(x[prob.nv:], len(prob.free), 3)
    c = ca.vertcat(ca.DM(prob.c0[:1]), cf, ca.DM(prob.c0[-1:]))
    # the lifted variables in units of their starting magnitudes: the virtual path's r-th
    # derivative grows like (segments)^r (snap ~1e5 on a 10-gate lap), and unscaled IPOPT took
    # steps of that size and 240 iterations
    v0, c0 = prob.split(prob.x0(values))
    p0 = np.einsum("rnj,ja->ran", prob.d, c0).reshape(12, n)
    l0 = np.einsum("rnj,j->rn", prob.basis, v0)
    p_scale = np.repeat(np.maximum(np.abs(p0).reshape(4, 3 * n).max(axis=1), 1.0), 3)
    l_scale = np.maximum(np.abs(l0).max(axis=1), 1.0)
    p_var, l_var = ca.SX.sym("P", 12, n), ca.SX.sym("L", 4, n)
    p_sym = ca.diag(ca.DM(p_scale)) @ p_var
    l_sym = ca.diag(ca.DM(l_scale)) @ l_var
    g, lbg, ubg = [], [], []

    def add(expr, lo, hi):
        expr = ca.vec(expr)
        g.append(expr)
        lbg.append(np.broadcast_to(lo, expr.shape[0]))
        ubg.append(np.broadcast_to(hi, expr.shape[0]))

    p_lin = ca.vertcat(*[(sparse_dm(prob.d[r]) @ c).T for r in range(4)])  # (12, N) rows r*3 + a
    l_lin = ca.vertcat(*[(sparse_dm(prob.basis[r]) @ v).T for r in range(4)])
    add(p_var - ca.diag(ca.DM(1.0 / p_scale)) @ p_lin, 0.0, 0.0)
    add(l_var - ca.diag(ca.DM(1.0 / l_scale)) @ l_lin, 0.0, 0.0)
    out = prob.funs[0](p_sym, ca.DM(prob.heading), l_sym)
    add(out[SAMPLE_ROWS["thrusts"], :], lim.thrust_min + lim.margin, lim.thrust_max - lim.margin)
    inside = np.flatnonzero(prob.inside).tolist()
    for bound, name in ((lim.max_speed, "velocity"), (lim.max_accel, "acceleration")):
        if bound is not None and inside:
            add(ca.sum1(out[SAMPLE_ROWS[name], inside] ** 2), 0.0, bound**2)
    add(l_sym[0, :], 1e-3, np.inf)
    names = ("velocity", "acceleration", "jerk", "snap")
    for col, cond in ((0, course.start.derivatives), (n - 1, course.finish.derivatives)):
        for r, name in enumerate(names):
            keep = np.flatnonzero(np.isfinite(cond[r]))
            if keep.size:
                rows = np.arange(SAMPLE_ROWS[name].start, SAMPLE_ROWS[name].stop)[keep]
                add(out[rows.tolist(), col] - ca.DM(cond[r][keep]), 0.0, 0.0)
    for gate, e0, e1, near in prob.gates:
        rot, centre = ca.DM(gate.rotation), ca.DM(gate.position)
        r_in2 = (gate.inner_radius - GATE_MARGIN) ** 2
        loc = rot.T @ ((ca.DM(e0) @ c).T - centre)
        vel = (ca.DM(e1) @ c).T
        add(loc[0], 0.0, 0.0)
        add(ca.sumsqr(loc[1:]), 0.0, r_in2)
        add((rot.T @ vel)[0] - MIN_CROSSING_COS * ca.sqrt(ca.sumsqr(vel) + 1e-12), 0.0, np.inf)
        for kd, (rows, sign) in near.items():
            loc_s = rot.T @ ((sparse_dm(rows) @ c).T - ca.repmat(centre, 1, len(rows)))  # (3, S)
            if kd == "tube":
                add(ca.sum1(loc_s[1:, :] ** 2), 0.0, r_in2)
            elif kd == "slab":
                add(ca.DM(sign).T * loc_s[0, :], 0.5 * gate.length + GATE_MARGIN, np.inf)
            else:
                add(ca.sum1(loc_s[1:, :] ** 2), (gate.outer_radius + GATE_MARGIN) ** 2, np.inf)
    for sph, rows in prob.spheres:
        rel = sparse_dm(rows) @ c - ca.repmat(ca.DM(sph.centre).T, len(rows), 1)
        add(ca.sum2(rel**2), (sph.radius + OBSTACLE_MARGIN) ** 2, np.inf)
    f = ca.dot(ca.DM(prob.weights), v) + prob.reg * ca.sum1(ca.diag(c.T @ sparse_dm(prob.gram) @ c))
    ipopt = {"print_level": 0, "tol": IPOPT_TOL, "max_iter": _max_iter(prob.ctx), "sb": "yes",
             "mu_init": MU_INIT}
    if np.isfinite(deadline):
        ipopt["max_wall_time"] = max(deadline - time.perf_counter(), 1.0)
    xx = ca.vertcat(x, ca.vec(p_var), ca.vec(l_var))
    solver = ca.nlpsol("path", "ipopt", {"x": xx, "f": f, "g": ca.vertcat(*g)},
                       {"print_time": False, "ipopt": ipopt})
    x0 = prob.x0(values)
    p0, l0 = p0 / p_scale[:, None], l0 / l_scale[:, None]
    lbx = np.r_[np.full(prob.nv, 1e-3), np.full(len(xx.nz) - prob.nv, -np.inf)]
    sol = solver(x0=np.r_[x0, p0.T.ravel(), l0.T.ravel()], lbx=lbx, ubx=np.inf,
                 lbg=np.concatenate(lbg), ubg=np.concatenate(ubg))
    stats = solver.stats()
    return np.asarray(sol["x"]).ravel()[:nx], stats
