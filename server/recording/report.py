"""Reports for a recording: Table-2 metrics, PNG plots and a one-page HTML summary.

Metrics (paper Table 2, DESIGN.md section 4), over the cycles in mode ``tracking`` after a
transient of ``skip`` seconds from the first tracking cycle:

- ``eps_x``, ``eps_y``: mean absolute error per axis between tip and reference [mm];
  ``eps``: mean Euclidean distance [mm]; each with its standard deviation over the cycles
  (the paper's ± is over repetitions: combine several reports for that).
- the target is the loop's reference ``r = r_AHV + r_d`` (eq. 25) on hardware; in
  simulation (``true_valve_x/y`` recorded) it is ``r_d`` + the true valve motion while
  compensation is on (the patient's valve may differ from the a-priori model);
- against the **true** tip (simulation; columns ``true_x/y``), the **measured** tip
  (segmentation; one sample per new frame, compared with the reference interpolated at the
  frame's exposure time, because the measurement is delayed) and the **EKF estimate**.
- when forbidden regions were active (``regions`` events) or the reference leaves the
  ``limits.position_max`` box, also the error against the reference projected onto the
  allowed set (the constrained-circle convention) and the worst intrusion of the tip into
  a forbidden region [mm].

Plots (matplotlib Agg, PNG): ``trajectory.png`` (paper Fig. 9: reference red, tip blue,
forbidden regions shaded red, allowed box dashed; plus x(t), y(t)), ``error_time.png``,
``error_phase.png`` (error per beat phase, phase = omega·t mod 2π with
omega = (omega_x + omega_y)/2 of the configured valve model, eqs. 31-32),
``tip_speed.png`` (per axis, with the speed limit), ``loop_timing.png`` (stage times,
cycle period). ``report.html`` embeds all PNGs (base64) so it is self-contained;
``metrics.json`` has the numbers.
"""

from __future__ import annotations

import base64
import html
import json
import math
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Polygon, Rectangle
from numpy.typing import NDArray

from rads_core.config import RadsConfig
from rads_core.regions import ConvexRegion, RegionError

from .reader import Recording

__all__ = [
    "ErrorMetrics",
    "ReportMetrics",
    "ReportResult",
    "compute_metrics",
    "make_report",
    "error_metrics",
    "phase_of",
]

PLOT_NAMES = ("trajectory", "error_time", "error_phase", "tip_speed", "loop_timing")
MM = 1e3


@dataclass(frozen=True)
class ErrorMetrics:
    """Tracking error of one tip signal against the reference, millimetres.

    ``eps_x_mm = mean|e_x|``, ``eps_y_mm = mean|e_y|``, ``eps_mm = mean ||e||`` (Table 2),
    their standard deviations, the RMS and maximum of ``||e||``, over ``n`` samples.
    """

    against: str
    n: int
    eps_x_mm: float
    eps_y_mm: float
    eps_mm: float
    std_x_mm: float
    std_y_mm: float
    std_mm: float
    rms_mm: float
    max_mm: float


@dataclass(frozen=True)
class ReportMetrics:
    """All numbers of a report (``metrics.json``)."""

    recording: str
    start_time_utc: str
    software_version: str
    complete: bool
    duration_s: float
    cycles: int
    frames: int
    tracking_cycles: int
    skipped_s: float
    evaluated_cycles: int
    heart_rate_bpm: float
    target: str
    errors: dict[str, ErrorMetrics]
    errors_projected: dict[str, ErrorMetrics]
    max_intrusion_mm: float | None
    detection_rate: float | None
    tip_speed_max_mm_s: tuple[float, float] | None
    speed_limit_mm_s: float
    loop_period_ms: dict[str, float]
    stage_ms: dict[str, dict[str, float]]
    writer: dict[str, float]
    notes: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class ReportResult:
    """Files written by :func:`make_report`."""

    metrics: ReportMetrics
    html: Path
    metrics_json: Path
    plots: dict[str, Path]


def error_metrics(tip: NDArray[np.float64], ref: NDArray[np.float64], against: str) -> ErrorMetrics | None:
    """Table-2 errors of ``tip`` (n, 2) [m] against ``ref`` (n, 2) [m]; rows with NaN skipped.

    Returns None when no row is finite.
    """
    tip = np.asarray(tip, dtype=float).reshape(-1, 2)
    ref = np.asarray(ref, dtype=float).reshape(-1, 2)
    if tip.shape != ref.shape:
        raise ValueError(f"tip shape {tip.shape} != reference shape {ref.shape}")
    ok = np.isfinite(tip).all(axis=1) & np.isfinite(ref).all(axis=1)
    if not ok.any():
        return None
    e = (tip[ok] - ref[ok]) * MM
    ax = np.abs(e)
    d = np.hypot(e[:, 0], e[:, 1])
    return ErrorMetrics(
        against=against, n=int(ok.sum()),
        eps_x_mm=float(ax[:, 0].mean()), eps_y_mm=float(ax[:, 1].mean()), eps_mm=float(d.mean()),
        std_x_mm=float(ax[:, 0].std()), std_y_mm=float(ax[:, 1].std()), std_mm=float(d.std()),
        rms_mm=float(np.sqrt(np.mean(d * d))), max_mm=float(d.max()),
    )


def phase_of(t: NDArray[np.float64], cfg: RadsConfig) -> NDArray[np.float64]:
    """Beat phase [rad, 0..2π) of times ``t`` [s]: ``omega·t mod 2π``, omega = mean(omega_x, omega_y)."""
    omega = 0.5 * (cfg.valve.omega_x + cfg.valve.omega_y)
    return np.mod(omega * np.asarray(t, dtype=float), 2.0 * math.pi)


# ------------------------------------------------------------------------------ data
@dataclass
class _Series:
    t: NDArray[np.float64]
    mode: NDArray[Any]
    ref: NDArray[np.float64]
    target: NDArray[np.float64]
    target_name: str
    true: NDArray[np.float64] | None
    est: NDArray[np.float64] | None
    meas: NDArray[np.float64] | None
    meas_t: NDArray[np.float64]
    meas_ref: NDArray[np.float64]
    meas_rows: NDArray[np.int64]
    eval_mask: NDArray[np.bool_]
    t_eval0: float
    regions: list[NDArray[np.float64]]
    region_times: list[tuple[float, list[NDArray[np.float64]]]]
    position_max: float


def _xy(rec: Recording, prefix: str) -> NDArray[np.float64] | None:
    if not (rec.has(f"{prefix}_x") and rec.has(f"{prefix}_y")):
        return None
    return np.stack([rec.field(f"{prefix}_x"), rec.field(f"{prefix}_y")], axis=1).astype(float)


def _series(rec: Recording, cfg: RadsConfig, skip: float, modes: Sequence[str]) -> _Series:
    t = rec.field("t").astype(float)
    n = t.size
    mode = rec.field("mode") if "mode" in rec.names else np.array([""] * n, dtype=object)
    ref = _xy(rec, "reference")
    if ref is None:
        ref = np.full((n, 2), np.nan)
    # what the tip should follow: in simulation desired + true valve motion (when
    # compensation is on), else the loop's reference r = r_AHV(model) + r_d
    target, target_name = ref, "reference"
    true_valve, desired = _xy(rec, "true_valve"), _xy(rec, "desired")
    if true_valve is not None and desired is not None and _xy(rec, "true") is not None:
        on = rec.field("valve_enabled").astype(bool) if "valve_enabled" in rec.names else np.ones(n, bool)
        target = desired + np.where(on[:, None], true_valve, 0.0)
        target_name = "desired + true valve"
    tracking = np.isin(mode, list(modes)) if modes else np.ones(n, bool)
    t_eval0 = float(t[tracking][0] + skip) if tracking.any() else math.inf
    eval_mask = tracking & (t >= t_eval0) & np.isfinite(t)
    meas = _xy(rec, "measured")
    meas_rows = np.zeros(0, dtype=np.int64)
    meas_t = np.zeros(0)
    meas_ref = np.zeros((0, 2))
    if meas is not None:
        # one sample per new frame (a detection repeated over cycles counts once)
        fi = rec.field("frame_index") if "frame_index" in rec.names else np.arange(n)
        new = np.ones(n, bool)
        new[1:] = fi[1:] != fi[:-1]
        if "frame_index" in rec.names and (fi >= 0).any():
            new &= fi >= 0
        found = np.isfinite(meas).all(axis=1)
        meas_rows = np.flatnonzero(new & found & eval_mask)
        te = rec.field("frame_t_exposure").astype(float) if "frame_t_exposure" in rec.names else t
        meas_t = np.where(np.isfinite(te[meas_rows]), te[meas_rows], t[meas_rows])
        okr = np.isfinite(target).all(axis=1) & np.isfinite(t)
        if okr.sum() >= 2:
            meas_ref = np.stack(
                [np.interp(meas_t, t[okr], target[okr, 0]),
                 np.interp(meas_t, t[okr], target[okr, 1])],
                axis=1,
            )
        else:
            meas_ref = np.full((meas_rows.size, 2), np.nan)
    region_times: list[tuple[float, list[NDArray[np.float64]]]] = []
    for ev in rec.events:
        if ev.kind == "regions" and isinstance(ev.data, dict):
            region_times.append(
                (ev.t, [np.asarray(v, dtype=float).reshape(-1, 2) for v in ev.data.values()])
            )
    return _Series(
        t=t, mode=mode, ref=ref, target=target, target_name=target_name, true=_xy(rec, "true"), est=_xy(rec, "estimate"), meas=meas,
        meas_t=meas_t, meas_ref=meas_ref, meas_rows=meas_rows, eval_mask=eval_mask,
        t_eval0=t_eval0, regions=rec.regions(), region_times=region_times,
        position_max=cfg.limits.position_max,
    )


def _active_regions(s: _Series, t: NDArray[np.float64]) -> list[tuple[NDArray[np.bool_], ConvexRegion]]:
    """(mask of samples at which the region was active, region) pairs."""
    out = []
    for k, (t0, verts_list) in enumerate(s.region_times):
        t1 = s.region_times[k + 1][0] if k + 1 < len(s.region_times) else math.inf
        t0 = -math.inf if k == 0 and not math.isfinite(t0) else t0
        mask = (t >= t0) & (t < t1)
        for v in verts_list:
            try:
                out.append((mask, ConvexRegion(v)))
            except RegionError:
                continue
    return out


def _project(ref: NDArray[np.float64], t: NDArray[np.float64], s: _Series) -> NDArray[np.float64]:
    """Reference projected onto the allowed set: the box, then out of active regions."""
    p = np.clip(ref, -s.position_max, s.position_max)
    for mask, region in _active_regions(s, t):
        inside = mask & np.asarray(region.contains(np.nan_to_num(p)), dtype=bool) & np.isfinite(p).all(axis=1)
        if inside.any():
            p[inside] = region.closest_point(p[inside])
    return p


def _intrusion(tip: NDArray[np.float64], t: NDArray[np.float64], s: _Series) -> float:
    worst = 0.0
    ok = np.isfinite(tip).all(axis=1)
    for mask, region in _active_regions(s, t):
        m = mask & ok
        if m.any():
            worst = max(worst, float(np.max(region.intrusion_depth(tip[m]))))
    return worst * MM


def _pct(x: NDArray[np.float64]) -> dict[str, float]:
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {}
    return {
        "mean": float(x.mean()), "p50": float(np.percentile(x, 50)),
        "p99": float(np.percentile(x, 99)), "max": float(x.max()),
    }


def compute_metrics(
    rec: Recording, *, skip: float = 2.0, modes: Sequence[str] = ("tracking",)
) -> ReportMetrics:
    """Table-2 metrics of a recording (see the module docstring).

    Parameters
    ----------
    rec : Recording
    skip : float
        Transient skipped after the first tracking cycle [s].
    modes : sequence of str
        Modes whose cycles are evaluated (empty: all cycles).
    """
    cfg = rec.config
    s = _series(rec, cfg, skip, modes)
    m = s.eval_mask
    errors: dict[str, ErrorMetrics] = {}
    projected: dict[str, ErrorMetrics] = {}
    notes: list[str] = []
    any_region = any(len(v) for _, v in s.region_times)
    need_projection = any_region or bool(
        (np.abs(s.target[m]) > s.position_max + 1e-12).any()
    )
    intrusion: float | None = None
    for name, tip, ref, tt in (
        ("true", s.true[m] if s.true is not None else None, s.target[m], s.t[m]),
        ("measured", s.meas[s.meas_rows] if s.meas is not None else None, s.meas_ref, s.meas_t),
        ("estimate", s.est[m] if s.est is not None else None, s.target[m], s.t[m]),
    ):
        if tip is None or tip.shape[0] == 0:
            continue
        em = error_metrics(tip, ref, name)
        if em is not None:
            errors[name] = em
        if need_projection:
            pm = error_metrics(tip, _project(ref.copy(), tt, s), name)
            if pm is not None:
                projected[name] = pm
            if intrusion is None and any_region:
                intrusion = _intrusion(tip, tt, s)
    if s.true is None:
        notes.append("no true tip (hardware run): errors are against the measured/estimated tip")
    if not m.any():
        notes.append("no cycle in the evaluated modes after the transient")
    # detection rate over new frames in evaluated cycles
    detection_rate = None
    if "frame_index" in rec.names and s.meas is not None:
        fi = rec.field("frame_index")
        new = np.ones(fi.size, bool)
        new[1:] = fi[1:] != fi[:-1]
        new &= (fi >= 0) & m
        if new.any():
            detection_rate = float(np.isfinite(s.meas[new]).all(axis=1).mean())
    tip_sig = s.true if s.true is not None else s.est
    speed_max = None
    if tip_sig is not None and m.sum() >= 3:
        v = _speed(s.t, tip_sig)
        vm = np.abs(v[m])
        if np.isfinite(vm).any():
            speed_max = (float(np.nanmax(vm[:, 0]) * MM), float(np.nanmax(vm[:, 1]) * MM))
    dt = np.diff(s.t) * MM
    stage_ms = {}
    for key in ("segmentation", "ekf", "mpc", "total"):
        name = f"time_{key}_ms"
        if name in rec.names:
            vals = _pct(rec.field(name).astype(float))
            if vals:
                stage_ms[key] = vals
    omega = 0.5 * (cfg.valve.omega_x + cfg.valve.omega_y)
    attrs = rec.attrs
    return ReportMetrics(
        recording=rec.id, start_time_utc=str(attrs.get("start_time_utc", "")),
        software_version=str(attrs.get("software_version", "")), complete=rec.complete,
        duration_s=rec.duration, cycles=rec.n_cycles, frames=rec.n_frames,
        tracking_cycles=int(np.isin(s.mode, list(modes)).sum()) if modes else rec.n_cycles,
        skipped_s=float(skip), evaluated_cycles=int(m.sum()),
        heart_rate_bpm=omega * 60.0 / (2.0 * math.pi), target=s.target_name, errors=errors,
        errors_projected=projected, max_intrusion_mm=intrusion,
        detection_rate=detection_rate, tip_speed_max_mm_s=speed_max,
        speed_limit_mm_s=cfg.limits.speed_max * MM, loop_period_ms=_pct(dt),
        stage_ms=stage_ms, writer={k: float(v) for k, v in rec.status.items()}, notes=notes,
    )


def _speed(t: NDArray[np.float64], p: NDArray[np.float64]) -> NDArray[np.float64]:
    """Per-axis tip velocity [m/s] by central differences, shape (n, 2)."""
    if t.size < 2:
        return np.full_like(p, np.nan)
    return np.stack([np.gradient(p[:, 0], t), np.gradient(p[:, 1], t)], axis=1)


# ------------------------------------------------------------------------------ plots
def _fig(w: float = 8.0, h: float = 4.5) -> Figure:
    fig = Figure(figsize=(w, h), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _legend(ax: Any) -> None:
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="upper right", fontsize=8)


def _tip(s: _Series) -> tuple[NDArray[np.float64] | None, str]:
    if s.true is not None:
        return s.true, "true tip"
    if s.est is not None:
        return s.est, "estimated tip"
    return s.meas, "measured tip"


def _plot_trajectory(s: _Series, path: Path) -> None:
    fig = _fig(11.0, 5.0)
    gs = fig.add_gridspec(2, 2, width_ratios=(1.1, 1.4))
    ax = fig.add_subplot(gs[:, 0])
    pm = s.position_max * MM
    ax.add_patch(Rectangle((-pm, -pm), 2 * pm, 2 * pm, fill=False, ls="--", color="0.4",
                           label="position limit"))
    for k, v in enumerate(s.regions):
        ax.add_patch(Polygon(v * MM, closed=True, color="red", alpha=0.2,
                             label="forbidden region" if k == 0 else None))
    tip, tip_label = _tip(s)
    m = s.eval_mask if s.eval_mask.any() else np.ones(s.t.size, bool)
    ax.plot(s.ref[m, 0] * MM, s.ref[m, 1] * MM, "r-", lw=1.2, label="reference r")
    if tip is not None:
        ax.plot(tip[m, 0] * MM, tip[m, 1] * MM, "b-", lw=0.9, label=tip_label)
    extent = [pm]
    for arr in (s.ref[m], tip[m] if tip is not None else None):
        if arr is not None and np.isfinite(arr).any():
            extent.append(float(np.nanmax(np.abs(arr))) * MM)
    lim = 1.15 * max(extent)
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_aspect("equal")
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("y [mm]")
    fig.suptitle("Tip trajectory (cf. paper Fig. 9): reference red, tip blue, forbidden regions red")
    _legend(ax)
    for row, axis in enumerate("xy"):
        a = fig.add_subplot(gs[row, 1])
        a.plot(s.t, s.ref[:, row] * MM, "r-", lw=1.0, label="reference")
        if tip is not None:
            a.plot(s.t, tip[:, row] * MM, "b-", lw=0.8, label=tip_label)
        if math.isfinite(s.t_eval0) and s.t.size:
            a.axvspan(s.t[0], s.t_eval0, color="0.9", label="not evaluated")
        a.set_ylabel(f"{axis} [mm]")
        if row == 1:
            a.set_xlabel("t [s]")
        else:
            _legend(a)
    fig.savefig(path)


def _plot_error_time(s: _Series, path: Path) -> None:
    fig = _fig()
    ax = fig.add_subplot(1, 1, 1)
    tip, label = _tip(s)
    if tip is not None:
        e = (tip - s.target) * MM
        ax.plot(s.t, np.hypot(e[:, 0], e[:, 1]), "k-", lw=0.9, label=f"|e| ({label})")
        ax.plot(s.t, e[:, 0], lw=0.7, label="e_x")
        ax.plot(s.t, e[:, 1], lw=0.7, label="e_y")
    if s.meas is not None and s.meas_rows.size:
        em = (s.meas[s.meas_rows] - s.meas_ref) * MM
        ax.plot(s.t[s.meas_rows], np.hypot(em[:, 0], em[:, 1]), ".", ms=2, color="tab:green",
                label="|e| measured (at exposure)")
    if math.isfinite(s.t_eval0) and s.t.size:
        ax.axvspan(s.t[0], s.t_eval0, color="0.9", label="not evaluated")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("error [mm]")
    ax.set_title("Tracking error over time")
    _legend(ax)
    fig.savefig(path)


def _plot_error_phase(s: _Series, cfg: RadsConfig, path: Path, bins: int = 24) -> None:
    fig = _fig()
    ax = fig.add_subplot(1, 1, 1)
    tip, label = _tip(s)
    m = s.eval_mask
    if tip is not None and m.any():
        e = (tip[m] - s.target[m]) * MM
        ph = phase_of(s.t[m], cfg)
        idx = np.minimum((ph / (2 * math.pi) * bins).astype(int), bins - 1)
        centers = (np.arange(bins) + 0.5) / bins * 360.0
        for series, name in ((np.hypot(e[:, 0], e[:, 1]), "|e|"), (np.abs(e[:, 0]), "|e_x|"),
                             (np.abs(e[:, 1]), "|e_y|")):
            ok = np.isfinite(series)
            cnt = np.bincount(idx[ok], minlength=bins)
            tot = np.bincount(idx[ok], weights=series[ok], minlength=bins)
            sq = np.bincount(idx[ok], weights=series[ok] ** 2, minlength=bins)
            with np.errstate(invalid="ignore", divide="ignore"):
                mean = tot / cnt
                std = np.sqrt(np.maximum(sq / cnt - mean**2, 0.0))
            ax.errorbar(centers, mean, yerr=std if name == "|e|" else None, marker="o", ms=3,
                        capsize=2, lw=1.0, label=name)
    ax.set_xlim(0, 360)
    ax.set_xlabel("beat phase ω·t mod 2π [deg]  (ω = mean(ω_x, ω_y) of the valve model)")
    ax.set_ylabel("error [mm]")
    ax.set_title(f"Error per beat phase ({label if tip is not None else 'no tip'})")
    _legend(ax)
    fig.savefig(path)


def _plot_tip_speed(s: _Series, cfg: RadsConfig, path: Path) -> None:
    fig = _fig()
    ax = fig.add_subplot(1, 1, 1)
    tip, label = _tip(s)
    if tip is not None and s.t.size >= 2:
        v = _speed(s.t, tip) * MM
        ax.plot(s.t, v[:, 0], lw=0.8, label="v_x")
        ax.plot(s.t, v[:, 1], lw=0.8, label="v_y")
    lim = cfg.limits.speed_max * MM
    ax.axhline(lim, color="r", ls="--", lw=0.8, label="speed limit")
    ax.axhline(-lim, color="r", ls="--", lw=0.8)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("tip speed [mm/s]")
    ax.set_title(f"Tip speed per axis ({label})")
    _legend(ax)
    fig.savefig(path)


def _plot_loop_timing(rec: Recording, s: _Series, path: Path) -> None:
    fig = _fig(10.0, 4.5)
    a1 = fig.add_subplot(1, 2, 1)
    for key in ("segmentation", "ekf", "mpc", "total"):
        name = f"time_{key}_ms"
        if name in rec.names and rec.has(name):
            a1.plot(s.t, rec.field(name), lw=0.6, label=key)
    if s.t.size >= 2:
        a1.plot(s.t[1:], np.diff(s.t) * MM, lw=0.6, color="0.5", label="cycle period")
    a1.set_xlabel("t [s]")
    a1.set_ylabel("time [ms]")
    a1.set_title("Loop timing")
    _legend(a1)
    a2 = fig.add_subplot(1, 2, 2)
    if rec.has("time_total_ms"):
        x = rec.field("time_total_ms").astype(float)
        x = x[np.isfinite(x)]
        if x.size:
            a2.hist(x, bins=50, color="tab:blue")
            a2.axvline(np.percentile(x, 99), color="r", ls="--", lw=0.8, label="p99")
            a2.legend(fontsize=8)
    a2.set_xlabel("whole-cycle compute time [ms]")
    a2.set_ylabel("cycles")
    fig.savefig(path)


# ------------------------------------------------------------------------------ html
def _fmt(x: Any, nd: int = 3) -> str:
    if x is None:
        return "–"
    if isinstance(x, float):
        return "–" if not math.isfinite(x) else f"{x:.{nd}f}"
    return html.escape(str(x))


def _error_table(title: str, errs: dict[str, ErrorMetrics]) -> str:
    if not errs:
        return ""
    rows = "".join(
        f"<tr><td>{html.escape(k)}</td><td>{e.n}</td><td>{_fmt(e.eps_x_mm)} ± {_fmt(e.std_x_mm)}</td>"
        f"<td>{_fmt(e.eps_y_mm)} ± {_fmt(e.std_y_mm)}</td><td>{_fmt(e.eps_mm)} ± {_fmt(e.std_mm)}</td>"
        f"<td>{_fmt(e.rms_mm)}</td><td>{_fmt(e.max_mm)}</td></tr>"
        for k, e in errs.items()
    )
    return (
        f"<h2>{html.escape(title)}</h2><table><tr><th>tip</th><th>samples</th>"
        "<th>ε<sub>x</sub> [mm]</th><th>ε<sub>y</sub> [mm]</th><th>ε [mm]</th><th>RMS [mm]</th>"
        f"<th>max [mm]</th></tr>{rows}</table>"
    )


def _html(metrics: ReportMetrics, plots: dict[str, Path], config_toml: str) -> str:
    def img(name: str) -> str:
        data = base64.b64encode(plots[name].read_bytes()).decode("ascii")
        return (f'<figure><img alt="{name}" src="data:image/png;base64,{data}">'
                f'<figcaption><a href="{plots[name].name}">{plots[name].name}</a></figcaption></figure>')

    mt = metrics
    lp = mt.loop_period_ms
    total = mt.stage_ms.get("total", {})
    facts = [
        ("recording", mt.recording), ("start (UTC)", mt.start_time_utc),
        ("software", mt.software_version), ("closed cleanly", "yes" if mt.complete else "no"),
        ("duration [s]", _fmt(mt.duration_s, 2)), ("cycles / frames", f"{mt.cycles} / {mt.frames}"),
        ("tracking cycles", mt.tracking_cycles),
        ("evaluated", f"{mt.evaluated_cycles} cycles after skipping {mt.skipped_s:g} s"),
        ("valve model rate [BPM]", _fmt(mt.heart_rate_bpm, 1)),
        ("errors against", mt.target),
        ("detection rate", _fmt(mt.detection_rate)),
        ("max tip speed x, y [mm/s]",
         "–" if mt.tip_speed_max_mm_s is None else
         f"{mt.tip_speed_max_mm_s[0]:.1f}, {mt.tip_speed_max_mm_s[1]:.1f} (limit {mt.speed_limit_mm_s:.1f})"),
        ("max intrusion [mm]", _fmt(mt.max_intrusion_mm)),
        ("cycle period p50 / p99 [ms]", f"{_fmt(lp.get('p50'), 2)} / {_fmt(lp.get('p99'), 2)}"),
        ("compute p50 / p99 / max [ms]",
         f"{_fmt(total.get('p50'), 2)} / {_fmt(total.get('p99'), 2)} / {_fmt(total.get('max'), 2)}"),
        ("writer drops (records / frames)",
         f"{int(mt.writer.get('dropped_records', 0))} / {int(mt.writer.get('dropped_frames', 0))}"),
    ]
    fact_rows = "".join(f"<tr><th>{html.escape(k)}</th><td>{_fmt(v)}</td></tr>" for k, v in facts)
    notes = "".join(f"<li>{html.escape(n)}</li>" for n in mt.notes)
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<title>RADS report {html.escape(mt.recording)}</title>
<style>
body {{ font-family: system-ui, sans-serif; margin: 1.5em; max-width: 1200px; }}
table {{ border-collapse: collapse; margin-bottom: 1em; }}
td, th {{ border: 1px solid #ccc; padding: 2px 8px; text-align: left; font-size: 0.9em; }}
figure {{ display: inline-block; margin: 0.3em; }} img {{ max-width: 100%; }}
.grid {{ display: grid; grid-template-columns: 1fr 1fr; gap: 0.5em; }}
pre {{ font-size: 0.75em; background: #f6f6f6; padding: 0.5em; }}
</style></head><body>
<h1>RADS session report — {html.escape(mt.recording)}</h1>
<table>{fact_rows}</table>
{_error_table("Tracking error (Table 2)", mt.errors)}
{_error_table("Against the reference projected onto the allowed region", mt.errors_projected)}
{f"<ul>{notes}</ul>" if notes else ""}
{img("trajectory")}
<div class="grid">{img("error_time")}{img("error_phase")}{img("tip_speed")}{img("loop_timing")}</div>
<details><summary>Configuration</summary><pre>{html.escape(config_toml)}</pre></details>
</body></html>
"""


def _jsonable(x: Any) -> Any:
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    return x


def make_report(
    recording: Recording | str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    *,
    skip: float = 2.0,
    modes: Sequence[str] = ("tracking",),
) -> ReportResult:
    """Write ``metrics.json``, the five PNG plots and ``report.html`` into ``out_dir``.

    Parameters
    ----------
    recording : Recording or path-like
    out_dir : path-like
        Created if missing.
    skip : float
        Transient skipped after the first tracking cycle [s] (stated in the report).
    modes : sequence of str
        Modes evaluated (default only ``tracking``).
    """
    own = not isinstance(recording, Recording)
    rec = recording if isinstance(recording, Recording) else Recording(recording)
    try:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        cfg = rec.config
        metrics = compute_metrics(rec, skip=skip, modes=modes)
        s = _series(rec, cfg, skip, modes)
        plots = {name: out / f"{name}.png" for name in PLOT_NAMES}
        _plot_trajectory(s, plots["trajectory"])
        _plot_error_time(s, plots["error_time"])
        _plot_error_phase(s, cfg, plots["error_phase"])
        _plot_tip_speed(s, cfg, plots["tip_speed"])
        _plot_loop_timing(rec, s, plots["loop_timing"])
        mj = out / "metrics.json"
        mj.write_text(json.dumps(_jsonable(asdict(metrics)), indent=2), encoding="utf-8")
        page = out / "report.html"
        page.write_text(_html(metrics, plots, str(rec.attrs.get("config_toml", ""))), encoding="utf-8")
        return ReportResult(metrics=metrics, html=page, metrics_json=mj, plots=plots)
    finally:
        if own:
            rec.close()
