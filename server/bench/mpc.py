"""``rads bench mpc``: per-solve time of the project's MPC step against two references.

The same problems (states of a simulated valve-following run: the nominal kinematics driven
by the MPC itself, with measurement-like noise on the tip, a clinician offset that changes
now and then, and a forbidden region in the second half of the run) are solved by

1. ``rads TipMpc``: :class:`rads_core.mpc.TipMpc` - OSQP set up once, values updated, warm
   started (the whole :meth:`~rads_core.mpc.TipMpc.solve` call is timed, including the
   Jacobian, the half-plane choice and the updates);
2. ``cvxpy``: the same QP written the obvious way in cvxpy (:func:`cvxpy_solve`: variables,
   constraints and objective built from the paper's equations on every call, then
   ``Problem.solve()`` with cvxpy's default solver), timed build + solve;
3. ``clarabel``: the interior-point solver Clarabel on exactly the QP matrices TipMpc wrote
   (:func:`clarabel_solve`), timed solver construction + solve (Clarabel has no warm start).

It prints one table with p50/p99 per solver, the ratio to TipMpc, and how well the
solutions agree (tip-space difference of the applied increment ``|J_R da|`` and of the
predicted positions). Timings on a shared machine vary: the load average is printed.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rads_core.config import RadsConfig, replace
from rads_core.kinematics import SheathGeometry, input_jacobian, input_to_tip
from rads_core.mpc import MpcResult, MpcState, QpData, TipMpc
from rads_core.regions import ConvexRegion
from rads_core.valve import ValveModel
from server.bench._report import summary, write_json
from server.cli._common import CliError, add_config_argument, guarded, load_config

FloatArray = NDArray[np.float64]


def cvxpy_solve(
    cfg: RadsConfig,
    geom: SheathGeometry,
    period: float,
    state: MpcState,
    reference: FloatArray,
    halfplanes: FloatArray,
    *,
    limits: tuple[float, float] | None = None,
    solver: str | None = None,
) -> tuple[FloatArray, FloatArray, str]:
    """The MPC QP written the obvious way in cvxpy, rebuilt on every call.

    Same problem as :class:`rads_core.mpc.TipMpc` (eqs. 20-21, 26, 23-24 exact, 45, the
    region half-planes ``halfplanes`` (R, 3) ``[n_x, n_y, b]`` as TipMpc chose them), with
    the same L1 + L2 slack, in the same units (positions in mm, cost in mm^2; in plain SI
    the cost is ~1e-6 and the solvers' default tolerances give answers tens of micrometres
    off). Returns ``(a_0 (2,) SI, predicted (N, 2) m, solver name)``.
    """
    import cvxpy as cp

    mm = 1e3
    mc = cfg.mpc
    n_h, n_c, n_m = mc.horizon, mc.control_horizon, mc.cost_start
    pmax, vmax = limits if limits is not None else (cfg.limits.position_max, cfg.limits.speed_max)
    lam = np.asarray(mc.input_weight if mc.parametrisation == "arc" else mc.input_weight_curvature)
    jac = np.asarray(input_jacobian(geom, state.u, mc.parametrisation))[:2] * mm
    a = cp.Variable((n_c, 2))
    p = cp.Variable((n_h + 1, 2))  # mm
    s_box = cp.Variable(n_h, nonneg=True)  # mm
    cons = [p[0] == state.p[:2] * mm]
    for j in range(n_h):
        cons.append(p[j + 1] == p[j] + jac @ a[min(j, n_c - 1)])
    if mc.speed_constraint == "exact":
        for j in range(n_c):
            cons.append(cp.abs(p[j + 1] - p[j]) <= vmax * period * mm)
    else:
        bound = np.abs(np.linalg.pinv(jac) @ np.array([vmax, vmax]) * period * mm)
        cons.append(cp.abs(a) <= np.tile(bound, (n_c, 1)))
    for j in range(1, n_h + 1):
        cons.append(cp.abs(p[j]) <= pmax * mm + s_box[j - 1])
    slack = [s_box]
    if len(halfplanes):
        s_reg = cp.Variable(n_h, nonneg=True)
        slack.append(s_reg)
        for n_x, n_y, b in halfplanes:
            cons.append(p[1:] @ np.array([n_x, n_y]) <= (b - mc.region_margin) * mm + s_reg)
    cost = cp.sum_squares(p[n_m:] - reference[n_m - 1:] * mm)
    prev = state.a_prev
    for i in range(n_c):
        cost += cp.sum_squares(cp.multiply(lam * mm, a[i] - prev) / period**2)
        prev = a[i]
    for s in slack:  # SI weights: L1 [1/m] on a m^2 cost -> x1e3 per mm; L2 unchanged
        cost += mc.slack_weight * mm * cp.sum(s) + mc.slack_weight_l2 * cp.sum_squares(s)
    prob = cp.Problem(cp.Minimize(cost), cons)
    if solver is None:
        prob.solve()
    else:
        prob.solve(solver=solver)
    if a.value is None or p.value is None:
        raise RuntimeError(f"cvxpy did not solve the problem: {prob.status}")
    _LAST_OBJECTIVE[0] = float(prob.value) / mm**2
    return (
        np.asarray(a.value[0]), np.asarray(p.value[1:]) / mm, str(prob.solver_stats.solver_name)
    )


def last_cvxpy_objective() -> float:
    """Objective (SI) of the last :func:`cvxpy_solve` call."""
    return _LAST_OBJECTIVE[0]


_LAST_OBJECTIVE = [float("nan")]


def clarabel_solve(qp: QpData) -> FloatArray:
    """Solve TipMpc's QP (``lower <= A x <= upper``) with Clarabel; returns ``x``."""
    import clarabel
    from scipy import sparse

    inf = 1e29
    eq = np.abs(qp.upper - qp.lower) <= 1e-15
    up = ~eq & (qp.upper < inf)
    lo = ~eq & (qp.lower > -inf)
    A = qp.A.tocsr()
    blocks = [A[eq], A[up], -A[lo]]
    rhs = np.concatenate([qp.upper[eq], qp.upper[up], -qp.lower[lo]])
    Ac = sparse.vstack(blocks, format="csc")
    cones = [clarabel.ZeroConeT(int(eq.sum())), clarabel.NonnegativeConeT(int(up.sum() + lo.sum()))]
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    solver = clarabel.DefaultSolver(qp.P, qp.q, Ac, rhs, cones, settings)
    sol = solver.solve()
    return np.asarray(sol.x)


def make_problems(
    cfg: RadsConfig, n: int, seed: int
) -> list[tuple[MpcState, FloatArray, list[ConvexRegion]]]:
    """States of a seeded, simulated valve-following run (nominal plant driven by TipMpc)."""
    rng = np.random.default_rng(seed)
    geom = SheathGeometry.from_config(cfg.geometry)
    period = cfg.loop.period
    mpc = TipMpc(cfg.mpc, cfg.limits, geom, period)
    valve = ValveModel.from_config(cfg.valve)
    par = cfg.mpc.parametrisation
    n_h = cfg.mpc.horizon
    u = np.array([0.0, 1.0]) if par == "arc" else np.zeros(2)
    a_prev = np.zeros(2)
    offset = np.zeros(2)
    region = ConvexRegion([(0.003, -0.012), (0.012, -0.012), (0.012, 0.012), (0.003, 0.012)])
    out = []
    for k in range(n):
        if k % 50 == 0:
            offset = rng.uniform(-2e-3, 2e-3, 2)
        t = (k + 1 + np.arange(n_h)) * period
        ref = np.asarray(valve.position(t)) + offset
        p = np.asarray(input_to_tip(geom, u, par)) + np.append(rng.normal(0.0, 1e-4, 2), 0.0)
        state = MpcState(p=p, u=u, a_prev=a_prev)
        regions = [region] if k >= n // 2 else []
        out.append((state, ref, regions))
        res = mpc.solve(state, ref, regions)
        if res.ok:
            u, a_prev = res.u_next, res.a
        else:
            a_prev = np.zeros(2)
    return out


def run(cfg: RadsConfig, n: int, seed: int, *, cvxpy_solver: str | None = None,
        show_progress: bool = True) -> dict[str, Any]:
    """Run the benchmark; returns the figures (times in ms, agreement in micrometres)."""
    from tqdm import tqdm

    geom = SheathGeometry.from_config(cfg.geometry)
    period = cfg.loop.period
    problems = make_problems(cfg, n, seed)
    mpc = TipMpc(cfg.mpc, cfg.limits, geom, period)
    t_ours: list[float] = []
    t_cvx: list[float] = []
    t_cla: list[float] = []
    c_ours: list[float] = []
    c_cvx: list[float] = []
    c_cla: list[float] = []
    d_cvx_a: list[float] = []
    d_cvx_p: list[float] = []
    d_cla_a: list[float] = []
    d_cla_p: list[float] = []
    failures = 0
    solver_name = ""
    iters: list[int] = []
    for state, ref, regions in tqdm(problems, desc="bench mpc", disable=not show_progress,
                                    file=sys.stderr):
        c0 = time.thread_time()
        res: MpcResult = mpc.solve(state, ref, regions)
        c_ours.append(time.thread_time() - c0)
        t_ours.append(res.solve_time)
        iters.append(res.iterations)
        if not res.ok:
            failures += 1
            continue
        jac = np.asarray(input_jacobian(geom, state.u, cfg.mpc.parametrisation))[:2]
        qp = mpc.qp_data()
        t0, c0 = time.perf_counter(), time.thread_time()
        a_c, p_c, solver_name = cvxpy_solve(cfg, geom, period, state, ref, res.halfplanes,
                                            limits=mpc.limits, solver=cvxpy_solver)
        t_cvx.append(time.perf_counter() - t0)
        c_cvx.append(time.thread_time() - c0)
        d_cvx_a.append(float(np.max(np.abs(jac @ (a_c - res.a)))))
        d_cvx_p.append(float(np.max(np.abs(p_c - res.predicted))))
        t0, c0 = time.perf_counter(), time.thread_time()
        x = clarabel_solve(qp)
        t_cla.append(time.perf_counter() - t0)
        c_cla.append(time.thread_time() - c0)
        a_k = x[qp.a_offset:qp.a_offset + 2]
        p_k = x[:qp.n_p].reshape(-1, 2) / 1e3  # TipMpc's internal unit is mm
        d_cla_a.append(float(np.max(np.abs(jac @ (a_k - res.a)))))
        d_cla_p.append(float(np.max(np.abs(p_k - res.predicted))))
    ours = summary(t_ours, scale=1e3, suffix="_ms")
    ours_cpu = summary(c_ours, scale=1e3, suffix="_ms")
    rows = [
        {"solver": "rads TipMpc (OSQP, built once, warm)", **ours,
         "cpu_p50_ms": ours_cpu["p50_ms"], "cpu_p99_ms": ours_cpu["p99_ms"],
         "ratio_p50": 1.0, "agree_a_um": 0.0, "agree_pred_um": 0.0},
    ]
    for name, times, cpu, da, dp in (
        (f"cvxpy rebuilt each call ({solver_name or 'default'})", t_cvx, c_cvx, d_cvx_a, d_cvx_p),
        ("clarabel on the same QP (setup+solve)", t_cla, c_cla, d_cla_a, d_cla_p),
    ):
        if not times:
            continue
        pc = summary(times, scale=1e3, suffix="_ms")
        pcpu = summary(cpu, scale=1e3, suffix="_ms")
        rows.append({
            "solver": name, **pc,
            "cpu_p50_ms": pcpu["p50_ms"], "cpu_p99_ms": pcpu["p99_ms"],
            "ratio_p50": pc["p50_ms"] / ours["p50_ms"],
            "agree_a_um": float(np.max(da)) * 1e6, "agree_pred_um": float(np.max(dp)) * 1e6,
        })
    return {
        "problems": n,
        "seed": seed,
        "parametrisation": cfg.mpc.parametrisation,
        "speed_constraint": cfg.mpc.speed_constraint,
        "horizon": cfg.mpc.horizon,
        "control_horizon": cfg.mpc.control_horizon,
        "rads_failures": failures,
        "rads_iterations_p50": float(np.median(iters)),
        "loadavg_1min": os.getloadavg()[0],
        "cpus": os.cpu_count(),
        "rows": rows,
    }


def format_table(out: dict[str, Any]) -> str:
    """The benchmark figures as a plain-text table."""
    lines = [
        f"rads bench mpc: {out['problems']} valve-following problems (seed {out['seed']}, "
        f"{out['parametrisation']}, speed {out['speed_constraint']}, N={out['horizon']}, "
        f"N_c={out['control_horizon']}; a forbidden region in the second half)",
        f"{'solver':44s} {'p50 ms':>8s} {'p99 ms':>8s} {'cpu p50':>8s} {'cpu p99':>8s} "
        f"{'x rads':>7s} {'max|J da| um':>13s} {'max|dp| um':>11s}",
    ]
    for r in out["rows"]:
        lines.append(
            f"{r['solver']:44s} {r['p50_ms']:8.3f} {r['p99_ms']:8.3f} {r['cpu_p50_ms']:8.3f} "
            f"{r['cpu_p99_ms']:8.3f} {r['ratio_p50']:7.1f} "
            f"{r['agree_a_um']:13.4f} {r['agree_pred_um']:11.4f}"
        )
    lines.append(
        "(wall and thread CPU time per solve; 'x rads' = wall p50 / TipMpc wall p50; agreement "
        "= max over problems of the tip-space difference of a_0 and of the predicted path)"
    )
    lines.append(
        f"TipMpc: {out['rads_failures']} failed solves, median {out['rads_iterations_p50']:.0f} "
        f"ADMM iterations; load average {out['loadavg_1min']:.2f} on {out['cpus']} shared cores "
        "(timings move with the load)"
    )
    return "\n".join(lines)


@guarded
def _main(args: argparse.Namespace) -> int:
    if args.problems < 1:
        raise CliError(f"--problems must be >= 1, got {args.problems}")
    cfg = load_config(args.config)
    if args.parametrisation:
        cfg = replace(cfg, mpc={"parametrisation": args.parametrisation})
    out = run(cfg, args.problems, args.seed, cvxpy_solver=args.cvxpy_solver,
              show_progress=not args.quiet and sys.stderr.isatty())
    if args.json != "-":  # with --json - only the JSON, on stdout
        print(format_table(out))
    if args.json:
        write_json(out, args.json)
    return 0


def register(bench_sub: argparse._SubParsersAction) -> None:
    """Add ``rads bench mpc``."""
    p = bench_sub.add_parser(
        "mpc", help="MPC solve time vs cvxpy and clarabel on the same problems",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--problems", type=int, default=200, help="number of problems (default 200)")
    p.add_argument("--seed", type=int, default=0, help="random seed of the simulated run")
    p.add_argument("--parametrisation", choices=("curvature", "arc"), default=None,
                   help="override mpc.parametrisation")
    p.add_argument("--cvxpy-solver", default=None,
                   help="solver name for cvxpy (default: cvxpy's own default)")
    p.add_argument("--json", metavar="OUT", default=None, help="also write the figures (- : stdout only)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_config_argument(p)
    p.set_defaults(func=_main)
