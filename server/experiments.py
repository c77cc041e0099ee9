"""The three experiments of the paper's Table 2 / Fig. 9 on the simulator (DESIGN.md section 4).

Cases
-----
``circle``
    ``r_d`` follows a circle of radius 6 mm at 2 mm/s around the straight pose, ``r_AHV = 0``
    (valve compensation off); one full revolution after the transient.
``constrained-circle``
    The same circle with a forbidden region ``x > 4 mm`` (a convex polygon
    ``4 mm <= x <= 20 mm``, ``|y| <= 20 mm``). The error is taken against the reference
    *projected onto the allowed region* (the closest allowed point), the worst intrusion of
    the true tip into the region is reported on its own.
``ahv``
    Aortic valve motion tracking: ``r = r_AHV`` (eqs. 31-32, Table 1), ``r_d = 0``, tip
    speed <= 20 mm/s per axis, ``|p_x|, |p_y| <= 10 mm`` (the configured limits).

Metrics (per repetition, then mean and std over repetitions)
-------------------------------------------------------------
``eps_x``, ``eps_y``: mean absolute error per axis; ``eps``: mean Euclidean distance.
Against the TRUE simulated tip at every cycle (primary), and against the MEASURED tip (the
segmented position, compared with the reference at the frame's exposure time). The target
is ``r(t) = r_AHV(t) + r_d(t)`` with the *true* valve motion of the simulated patient (it
equals the a-priori model with the default ``[heart]``). The first ``skip`` seconds
(default 2 s = 50 cycles) are transient and not counted. Repetition ``i`` uses seed
``seed + i`` for the plant, the heart and the RANSAC streams.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rads_core.config import RadsConfig, replace

from .backends import build_sim_backend
from .clock import SimClock
from .commands import AddRegion, SetDesired, SetTrajectory, SetValveCompensation, Start
from .controllers import CONTROLLERS
from .loop import ControlService

__all__ = [
    "CASES",
    "Case",
    "RunResult",
    "RunMetrics",
    "ExperimentResult",
    "run_once",
    "run_experiment",
    "compute_metrics",
    "project_allowed",
    "PAPER",
]

CIRCLE_RADIUS = 0.006
CIRCLE_SPEED = 0.002
CONSTRAINT_X = 0.004
#: Forbidden region of the constrained circle: x > 4 mm (a large convex box) [m].
CONSTRAINT_REGION = ((CONSTRAINT_X, -0.02), (0.02, -0.02), (0.02, 0.02), (CONSTRAINT_X, 0.02))

#: The paper's hardware results (Table 2), mm: (mean, std) of eps.
PAPER = {"circle": (0.89, 0.08), "constrained-circle": (0.97, 0.17), "ahv": (1.68, 0.53)}


@dataclass(frozen=True)
class Case:
    """One scenario with its defaults."""

    name: str
    repetitions: int
    duration: float
    skip: float
    valve: bool
    circle: bool
    constrained: bool
    description: str


_REV = 2 * math.pi * CIRCLE_RADIUS / CIRCLE_SPEED  # one revolution, 18.85 s

CASES: dict[str, Case] = {
    "circle": Case("circle", 12, 2.0 + _REV, 2.0, False, True, False,
                   "circle r = 6 mm at 2 mm/s, r_AHV = 0"),
    "constrained-circle": Case("constrained-circle", 12, 2.0 + _REV, 2.0, False, True, True,
                               "circle r = 6 mm at 2 mm/s with x <= 4 mm, r_AHV = 0"),
    "ahv": Case("ahv", 30, 12.0, 2.0, True, False, False,
                "aortic valve motion (Table 1), r_d = 0"),
}


def project_allowed(points: NDArray[np.float64], regions: list[Any]) -> NDArray[np.float64]:
    """Project points inside any forbidden region onto its boundary (closest allowed point).

    Parameters
    ----------
    points : ndarray (..., 2)
        Reference points [m].
    regions : list of ConvexRegion
        Forbidden regions.
    """
    p = np.array(points, dtype=float, copy=True)
    for reg in regions:
        inside = np.asarray(reg.contains(p), dtype=bool)
        if np.any(inside):
            p[inside] = np.asarray(reg.closest_point(p[inside]), dtype=float)
    return p


@dataclass
class RunResult:
    """Per-cycle series of one repetition (SI)."""

    case: str
    controller: str
    seed: int
    t: NDArray[np.float64]
    true_tip: NDArray[np.float64]
    target: NDArray[np.float64]
    target_projected: NDArray[np.float64]
    measured_t: NDArray[np.float64]
    measured: NDArray[np.float64]
    measured_target: NDArray[np.float64]
    intrusion: NDArray[np.float64]
    cycle_time: NDArray[np.float64]
    modes: list[str]
    regions: list[NDArray[np.float64]]
    clamp_counts: dict[str, int]
    transitions: list[dict[str, Any]]
    skip: float


@dataclass(frozen=True)
class RunMetrics:
    """Errors of one repetition [m]."""

    eps_x: float
    eps_y: float
    eps: float
    meas_eps_x: float
    meas_eps_y: float
    meas_eps: float
    max_intrusion: float
    samples: int
    measured_samples: int
    tracking_fraction: float


def compute_metrics(run: RunResult) -> RunMetrics:
    """Table-2 metrics of one run after the transient (see module docstring)."""
    keep = run.t >= run.t[0] + run.skip - 1e-9
    err = run.true_tip[keep, :2] - run.target_projected[keep]
    mk = run.measured_t >= run.t[0] + run.skip - 1e-9
    merr = run.measured[mk] - run.measured_target[mk]
    tracking = float(np.mean([m == "tracking" for m, k in zip(run.modes, keep, strict=True) if k])) if keep.any() else 0.0

    def _m(a: NDArray[np.float64]) -> tuple[float, float, float]:
        if a.shape[0] == 0:
            return (math.nan, math.nan, math.nan)
        return (float(np.mean(np.abs(a[:, 0]))), float(np.mean(np.abs(a[:, 1]))),
                float(np.mean(np.hypot(a[:, 0], a[:, 1]))))

    ex, ey, e = _m(err)
    mx, my, me = _m(merr)
    intr = float(np.max(run.intrusion[keep])) if keep.any() and run.intrusion.size else 0.0
    return RunMetrics(ex, ey, e, mx, my, me, intr, int(keep.sum()), int(mk.sum()), tracking)


def _case_config(cfg: RadsConfig, seed: int, images: bool) -> RadsConfig:
    return replace(cfg, plant={"use_images": bool(images), "seed": int(seed)},
                   segmentation={"seed": int(seed)})


def run_once(
    case: str,
    cfg: RadsConfig,
    *,
    seed: int = 0,
    controller: str = "mpc",
    duration: float | None = None,
    skip: float | None = None,
    images: bool = True,
    on_cycle: Callable[[int, int], None] | None = None,
) -> RunResult:
    """Run one repetition of ``case`` on the simulator, deterministically for ``seed``.

    Parameters
    ----------
    case : str
        ``circle``, ``constrained-circle`` or ``ahv``.
    cfg : RadsConfig
        Base configuration (plant, MPC, EKF, ... as configured).
    seed : int
        Seed of the plant/heart/RANSAC streams.
    controller : str
        ``mpc``, ``mpc-no-preview`` or ``pid``.
    duration, skip : float, optional
        Simulated duration and transient [s] (defaults per case).
    images : bool
        Render and segment ultrasound frames (False: noisy positions).
    on_cycle : callable (k, n), optional
        Progress callback.
    """
    if case not in CASES:
        raise ValueError(f"case: {case!r} is not one of {', '.join(CASES)}")
    if controller not in CONTROLLERS:
        raise ValueError(f"controller: {controller!r} is not one of {', '.join(CONTROLLERS)}")
    spec = CASES[case]
    duration = spec.duration if duration is None else float(duration)
    skip = spec.skip if skip is None else float(skip)
    if not duration > 0:
        raise ValueError(f"duration: must be > 0 s, got {duration!r}")
    if not 0 <= skip < duration:
        raise ValueError(f"skip: must be in [0, duration), got {skip!r}")
    rcfg = _case_config(cfg, seed, images)
    clock = SimClock(0.0)
    backend = build_sim_backend(rcfg, clock, seed)
    svc = ControlService(rcfg, backend.actuators, backend.frames, clock=clock,
                         beats=backend.beats, controller=controller, truth=backend.truth)
    cmds: list[Any] = [SetValveCompensation(spec.valve)]
    if spec.circle:
        cmds.append(SetTrajectory("circle", radius=CIRCLE_RADIUS, speed=CIRCLE_SPEED))
    else:
        cmds.append(SetDesired(0.0, 0.0))
    if spec.constrained:
        cmds.append(AddRegion(CONSTRAINT_REGION, id="x_max"))
    cmds.append(Start(source="experiment"))
    for c in cmds:
        res = svc.submit(c)
        if not res.accepted:
            raise RuntimeError(f"experiment command {c} rejected: {res.message}")
    n = int(round(duration / rcfg.loop.period))
    t = np.empty(n)
    tip = np.empty((n, 3))
    desired = np.empty((n, 2))
    cyc = np.empty(n)
    modes: list[str] = []
    mt: list[float] = []
    mz: list[tuple[float, float]] = []
    world = backend.world
    try:
        for k in range(n):
            s = svc.run_steps(1)
            t[k] = s.t
            truth = s.truth or {}
            tip[k] = np.asarray(truth.get("tip", (math.nan,) * 3), dtype=float)
            desired[k] = s.desired
            cyc[k] = s.loop_stats.stage_ms.get("total", math.nan) * 1e-3
            modes.append(s.mode)
            if s.measured is not None and s.measured_t is not None:
                mt.append(s.measured_t)
                mz.append((s.measured[0], s.measured[1]))
            if on_cycle is not None:
                on_cycle(k, n)
        final = svc.snapshot()
    finally:
        svc.stop()
        backend.close()
    valve_true = (np.asarray(world.valve_position(t), dtype=float) if spec.valve
                  else np.zeros((n, 2)))
    target = desired + valve_true
    from rads_core.regions import ConvexRegion

    regions = [ConvexRegion(np.asarray(v, float)) for v in final.regions.values()]
    target_proj = project_allowed(target, regions)
    mt_a = np.asarray(mt, dtype=float)
    mz_a = np.asarray(mz, dtype=float).reshape(-1, 2)
    # reference at the exposure times: r_d interpolated on the cycle grid + true valve
    md = np.column_stack([np.interp(mt_a, t, desired[:, 0]), np.interp(mt_a, t, desired[:, 1])]) \
        if mt_a.size else np.zeros((0, 2))
    if spec.valve and mt_a.size:
        md = md + np.asarray(world.valve_position(mt_a), dtype=float)
    md = project_allowed(md, regions) if mt_a.size else md
    if regions:
        intr = np.max(np.stack([np.asarray(r.intrusion_depth(tip[:, :2]), dtype=float)
                                for r in regions]), axis=0)
    else:
        intr = np.zeros(n)
    return RunResult(
        case=case, controller=controller, seed=seed, t=t, true_tip=tip, target=target,
        target_projected=target_proj, measured_t=mt_a, measured=mz_a, measured_target=md,
        intrusion=intr, cycle_time=cyc, modes=modes,
        regions=[np.asarray(r.vertices) for r in regions],
        clamp_counts=dict(final.clamp_counts),
        transitions=[tr.to_dict() for tr in final.transitions], skip=skip,
    )


def _ms(values: list[float]) -> dict[str, float]:
    a = np.asarray(values, dtype=float) * 1e3
    a = a[np.isfinite(a)]
    if a.size == 0:
        return {"mean": math.nan, "std": math.nan}
    return {"mean": float(a.mean()), "std": float(a.std(ddof=1)) if a.size > 1 else 0.0}


@dataclass
class ExperimentResult:
    """All repetitions of one case with one controller."""

    case: str
    controller: str
    repetitions: int
    seed: int
    images: bool
    duration: float
    skip: float
    period: float
    metrics: list[RunMetrics]
    cycle_times: NDArray[np.float64]
    runs: list[RunResult] = field(default_factory=list)
    wall_time: float = 0.0
    clamp_counts: dict[str, int] = field(default_factory=dict)
    config: RadsConfig | None = None

    def to_json(self) -> dict[str, Any]:
        """The ``--json`` document (shape fixed by issue 4, plus extra keys)."""
        m = self.metrics
        ct = self.cycle_times[np.isfinite(self.cycle_times)] * 1e3
        cfg = self.config or RadsConfig()
        return {
            "case": self.case,
            "controller": self.controller,
            "repetitions": self.repetitions,
            "eps_x_mm": _ms([r.eps_x for r in m]),
            "eps_y_mm": _ms([r.eps_y for r in m]),
            "eps_mm": _ms([r.eps for r in m]),
            "max_intrusion_mm": float(max((r.max_intrusion for r in m), default=0.0) * 1e3),
            "loop_ms": {"p50": float(np.percentile(ct, 50)) if ct.size else math.nan,
                        "p99": float(np.percentile(ct, 99)) if ct.size else math.nan},
            "measured": {
                "eps_x_mm": _ms([r.meas_eps_x for r in m]),
                "eps_y_mm": _ms([r.meas_eps_y for r in m]),
                "eps_mm": _ms([r.meas_eps for r in m]),
            },
            "per_repetition": [
                {"seed": self.seed + i, "eps_mm": r.eps * 1e3, "eps_x_mm": r.eps_x * 1e3,
                 "eps_y_mm": r.eps_y * 1e3, "measured_eps_mm": r.meas_eps * 1e3,
                 "max_intrusion_mm": r.max_intrusion * 1e3,
                 "tracking_fraction": r.tracking_fraction}
                for i, r in enumerate(m)
            ],
            "clamps": self.clamp_counts,
            "paper_eps_mm": dict(zip(("mean", "std"), PAPER[self.case], strict=True)),
            "settings": {
                "seed": self.seed,
                "images": self.images,
                "measurement": "rendered B-mode frames + RANSAC segmentation" if self.images
                else "noisy positions (plant.position_noise)",
                "duration_s": self.duration,
                "transient_skipped_s": self.skip,
                "transient_skipped_cycles": int(round(self.skip / self.period)),
                "period_s": self.period,
                "description": CASES[self.case].description,
                "error_reference": "reference projected onto the allowed region"
                if CASES[self.case].constrained else "reference",
                "image_delay_s": cfg.ultrasound.delay,
                "backlash_rad": list(cfg.plant.backlash),
                "mismatch": {"arc": cfg.plant.mismatch_arc, "link": cfg.plant.mismatch_link,
                             "tendon": cfg.plant.mismatch_tendon},
                "speed_max_mm_s": cfg.limits.speed_max * 1e3,
                "position_max_mm": cfg.limits.position_max * 1e3,
                "mpc_horizon": cfg.mpc.horizon,
                "parametrisation": cfg.mpc.parametrisation,
                "wall_time_s": self.wall_time,
            },
        }


def run_experiment(
    case: str,
    cfg: RadsConfig,
    *,
    repetitions: int | None = None,
    seed: int = 0,
    controller: str = "mpc",
    duration: float | None = None,
    skip: float | None = None,
    images: bool = True,
    keep_runs: int = 1,
    progress: Callable[[int, RunMetrics], None] | None = None,
) -> ExperimentResult:
    """Run ``repetitions`` seeded repetitions of ``case`` (defaults: 12 / 12 / 30).

    ``keep_runs`` repetitions keep their full time series (for ``--plot``).
    """
    spec = CASES[case] if case in CASES else None
    if spec is None:
        raise ValueError(f"case: {case!r} is not one of {', '.join(CASES)}")
    reps = spec.repetitions if repetitions is None else int(repetitions)
    if reps < 1:
        raise ValueError(f"repetitions: must be >= 1, got {reps}")
    dur = spec.duration if duration is None else float(duration)
    sk = spec.skip if skip is None else float(skip)
    if sk >= dur:
        sk = 0.0 if dur <= 0.5 else min(spec.skip, dur / 2)
    t0 = time.perf_counter()
    metrics: list[RunMetrics] = []
    runs: list[RunResult] = []
    cycle_times: list[NDArray[np.float64]] = []
    clamps: dict[str, int] = {}
    for i in range(reps):
        run = run_once(case, cfg, seed=seed + i, controller=controller, duration=dur, skip=sk,
                       images=images)
        m = compute_metrics(run)
        metrics.append(m)
        cycle_times.append(run.cycle_time)
        for k, v in run.clamp_counts.items():
            clamps[k] = clamps.get(k, 0) + int(v)
        if i < keep_runs:
            runs.append(run)
        if progress is not None:
            progress(i, m)
    return ExperimentResult(
        case=case, controller=controller, repetitions=reps, seed=seed, images=images,
        duration=dur, skip=sk, period=cfg.loop.period, metrics=metrics,
        cycle_times=np.concatenate(cycle_times) if cycle_times else np.zeros(0), runs=runs,
        wall_time=time.perf_counter() - t0, clamp_counts=clamps, config=cfg,
    )


def format_table(results: list[ExperimentResult]) -> str:
    """Table-2 style text: eps_x, eps_y, eps (mean +- std, mm), true and measured tip."""

    def pm(d: dict[str, float]) -> str:
        return f"{d['mean']:.3f} ± {d['std']:.3f}"

    lines = []
    head = (f"{'case':<19} {'controller':<15} {'N_r':>4}  {'tip':<8} {'eps_x [mm]':>15} "
            f"{'eps_y [mm]':>15} {'eps [mm]':>15}  {'intr. [mm]':>10} {'loop p50/p99 [ms]':>18}")
    lines.append(head)
    lines.append("-" * len(head))
    for r in results:
        j = r.to_json()
        lines.append(
            f"{r.case:<19} {r.controller:<15} {r.repetitions:>4}  {'true':<8} {pm(j['eps_x_mm']):>15} "
            f"{pm(j['eps_y_mm']):>15} {pm(j['eps_mm']):>15}  {j['max_intrusion_mm']:>10.3f} "
            f"{j['loop_ms']['p50']:>8.2f}/{j['loop_ms']['p99']:<8.2f}"
        )
        mj = j["measured"]
        lines.append(
            f"{'':<19} {'':<15} {'':>4}  {'measured':<8} {pm(mj['eps_x_mm']):>15} "
            f"{pm(mj['eps_y_mm']):>15} {pm(mj['eps_mm']):>15}"
        )
    if results:
        r0 = results[0]
        lines.append("")
        seen: list[str] = []
        durations: list[str] = []
        for r in results:
            if r.case not in seen:
                seen.append(r.case)
                durations.append(f"{r.case} {r.duration:.1f} s")
        lines.append(
            f"simulation, {'images + segmentation' if r0.images else 'noisy positions (no images)'}; "
            f"first {r0.skip:g} s ({int(round(r0.skip / r0.period))} cycles) skipped; "
            f"duration {', '.join(durations)}; seeds {r0.seed}..{r0.seed + r0.repetitions - 1}; "
            "errors against the true tip and the measured (segmented) tip"
        )
        lines.append("paper (hardware): " + ", ".join(
            f"{c} {PAPER[c][0]:.2f} ± {PAPER[c][1]:.2f} mm" for c in seen))
    return "\n".join(lines)


def plot_run(result: ExperimentResult, path: str) -> None:
    """Fig. 9 for the first kept repetition: path (reference red, tip blue, forbidden region
    shaded), x(t)/y(t), and the error over time; written with matplotlib's Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon

    if not result.runs:
        raise ValueError("plot: no repetition with a time series was kept")
    run = result.runs[0]
    mm = 1e3
    fig = plt.figure(figsize=(12, 7.5))
    gs = fig.add_gridspec(2, 2, width_ratios=(1.0, 1.3))
    ax = fig.add_subplot(gs[:, 0])
    keep = run.t >= run.t[0] + run.skip
    for verts in run.regions:
        ax.add_patch(Polygon(verts * mm, closed=True, facecolor="0.6", alpha=0.35,
                             edgecolor="0.3", hatch="//", label="forbidden region"))
    ax.plot(run.target[keep, 0] * mm, run.target[keep, 1] * mm, "r-", lw=1.5, label="reference r")
    ax.plot(run.true_tip[keep, 0] * mm, run.true_tip[keep, 1] * mm, "b-", lw=1.0,
            label="tip (true)")
    lim = max(8.0, float(np.nanmax(np.abs(run.target[:, :2]))) * mm + 1.5)
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_aspect("equal")
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("y [mm]")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower left", fontsize=8)
    m0 = compute_metrics(run)
    ax.set_title(f"{run.case} ({run.controller}, seed {run.seed}): eps = {m0.eps * mm:.3f} mm")
    ax2 = fig.add_subplot(gs[0, 1])
    tt = run.t - run.t[0]
    ax2.plot(tt, run.target[:, 0] * mm, "r-", lw=1.2, label="r_x")
    ax2.plot(tt, run.true_tip[:, 0] * mm, "b-", lw=0.9, label="p_x")
    ax2.plot(tt, run.target[:, 1] * mm, "r--", lw=1.2, label="r_y")
    ax2.plot(tt, run.true_tip[:, 1] * mm, "b--", lw=0.9, label="p_y")
    ax2.axvspan(0, run.skip, color="0.85", label="transient (skipped)")
    ax2.set_ylabel("position [mm]")
    ax2.legend(ncol=5, fontsize=7, loc="upper right")
    ax2.grid(alpha=0.3)
    ax3 = fig.add_subplot(gs[1, 1], sharex=ax2)
    err = np.hypot(*(run.true_tip[:, :2] - run.target_projected).T) * mm
    ax3.plot(tt, err, "b-", lw=0.9, label="|p - r| true tip")
    if run.measured_t.size:
        merr = np.hypot(*(run.measured - run.measured_target).T) * mm
        ax3.plot(run.measured_t - run.t[0], merr, ".", ms=2, color="tab:orange",
                 label="|z - r| measured tip")
    if run.regions:
        ax3.plot(tt, run.intrusion * mm, "k-", lw=0.8, label="intrusion")
    ax3.axvspan(0, run.skip, color="0.85")
    ax3.set_xlabel("time [s]")
    ax3.set_ylabel("error [mm]")
    ax3.grid(alpha=0.3)
    ax3.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)

