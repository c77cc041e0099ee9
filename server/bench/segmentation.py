"""``rads bench segmentation``: accuracy, detection and speed of the tip segmentation.

On seeded synthetic frames with ground truth (in plane, clutter on, tip anywhere in the
+-``limits.position_max`` box, in-plane speed up to 12 mm/s) and as many frames without the
sheath, one run prints:

(a) localisation error (mean, p95, mm) and detection rate versus RANSAC iterations
    (50..3200), against a very-high-iteration reference run of the same pipeline (Fig. 5b)
    and against the ground truth, plus false detections on the frames without the sheath;
(b) per-frame time p50/p99 at the configured iterations, split into blur, edges, RANSAC and
    refinement, on the full frame and in the search window the control loop uses (window
    centre = truth + 0.3 mm noise, like a filter prediction);
(c) the same frames through the alternatives: the paper's uniform triple sampling, and
    ``cv2.HoughCircles`` (HOUGH_GRADIENT and HOUGH_GRADIENT_ALT) tuned on a separate seeded
    tuning set (grid over dp/param1/param2, maximising detection with at most 5 % false
    detections, same blur, radius band and depth band as ours): error, detection, false
    detection, gross errors (> 1 mm) and time;
(d) the time to render one synthetic frame.

OpenCV runs on one thread (``cv2.setNumThreads(1)``). Times are wall-clock per frame
(``cpu`` columns: the thread's CPU time, less sensitive to other load on the machine).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import time
from collections.abc import Callable
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from rads_core.config import RadsConfig
from rads_core.segmentation import segment_tip
from rads_core.ultrasound import FrameTruth, UltrasoundRenderer
from server.bench._report import percentile
from server.cli._common import CliError, add_config_argument, guarded, load_config

SWEEP = (50, 100, 200, 400, 800, 1600, 3200)


def _frames(
    cfg: RadsConfig, renderer: UltrasoundRenderer, n: int, seed: int, visible: bool
) -> list[tuple[np.ndarray, FrameTruth]]:
    rng = np.random.default_rng(seed)
    box = cfg.limits.position_max
    out = []
    for _ in range(n):
        tip = rng.uniform(-box, box, 2)
        ang = rng.uniform(0, 2 * np.pi)
        vel = rng.uniform(0.0, 0.012) * np.array([math.cos(ang), math.sin(ang)])
        out.append(renderer.render(tip, rng=rng, speed_m_s=vel, sheath_visible=visible))
    return out


_pct = percentile  # nan for an empty sample


def _mean(a: list[float] | np.ndarray) -> float:
    arr = np.asarray(a, float)
    return float(arr.mean()) if arr.size else math.nan


class _Hough:
    """``cv2.HoughCircles`` with our blur, radius band and depth band; best circle only."""

    def __init__(self, cfg: RadsConfig, method: int, dp: float, p1: float, p2: float) -> None:
        us, seg = cfg.ultrasound, cfg.segmentation
        r_nom = cfg.geometry.sheath_radius / us.pixel_spacing
        self.r_lo = int(math.floor(r_nom * (1 - seg.radius_tolerance)))
        self.r_hi = int(math.ceil(r_nom * (1 + seg.radius_tolerance)))
        self.row_lo = seg.min_depth / us.pixel_spacing
        self.row_hi = us.depth / us.pixel_spacing
        self.top = max(0, int(self.row_lo - self.r_hi - 3))
        self.bottom = int(self.row_hi + self.r_hi + 3)
        self.sigma = seg.blur_sigma_px
        self.method, self.dp, self.p1, self.p2 = method, dp, p1, p2

    def label(self) -> str:
        name = "HOUGH_GRADIENT_ALT" if self.method == cv2.HOUGH_GRADIENT_ALT else "HOUGH_GRADIENT"
        return f"{name} dp={self.dp:g} p1={self.p1:g} p2={self.p2:g}"

    def __call__(self, img: np.ndarray) -> tuple[float, float] | None:
        band = img[self.top : self.bottom]
        if self.sigma > 0:
            band = cv2.GaussianBlur(band, (0, 0), self.sigma)
        circles = cv2.HoughCircles(
            band, self.method, dp=self.dp, minDist=4 * self.r_hi, param1=self.p1,
            param2=self.p2, minRadius=self.r_lo, maxRadius=self.r_hi,
        )
        if circles is None:
            return None
        for x, y, _r in circles.reshape(-1, 3):
            y = float(y) + self.top
            if self.row_lo <= y <= self.row_hi:
                return float(x), y
        return None


def _evaluate(
    detect: Callable[[np.ndarray], tuple[float, float] | None],
    visible: list[tuple[np.ndarray, FrameTruth]],
    empty: list[tuple[np.ndarray, FrameTruth]],
    mm_per_px: float,
) -> dict[str, Any]:
    errs, wall, cpu = [], [], []
    false = 0
    for img, truth in visible:
        t0, c0 = time.perf_counter(), time.thread_time()
        res = detect(img)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
        if res is not None:
            errs.append(math.hypot(res[0] - truth.tip_px[0], res[1] - truth.tip_px[1]) * mm_per_px)
    for img, _ in empty:
        t0, c0 = time.perf_counter(), time.thread_time()
        res = detect(img)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
        false += res is not None
    e = np.array(errs)
    return {
        "detected": len(errs) / max(len(visible), 1),
        "false": false / max(len(empty), 1),
        "mean": _mean(e), "p95": _pct(e, 95),
        "gross": float((e > 1.0).sum()) / max(len(visible), 1),
        "wall50": _pct(wall, 50) * 1e3, "wall99": _pct(wall, 99) * 1e3,
        "cpu50": _pct(cpu, 50) * 1e3, "cpu99": _pct(cpu, 99) * 1e3,
    }


def _tune_hough(
    cfg: RadsConfig, tune_vis: list, tune_empty: list, mm: float, progress: bool
) -> list[tuple[_Hough, dict[str, Any]]]:
    grids = {
        cv2.HOUGH_GRADIENT: [(dp, p1, p2) for dp in (1.0, 1.5, 2.0) for p1 in (60.0, 100.0, 150.0)
                             for p2 in (8.0, 12.0, 16.0, 20.0, 25.0, 30.0, 40.0)],
        cv2.HOUGH_GRADIENT_ALT: [(dp, p1, p2) for dp in (1.0, 1.5) for p1 in (100.0, 200.0, 300.0)
                                 for p2 in (0.5, 0.6, 0.7, 0.8, 0.9)],
    }
    best = []
    total = sum(len(g) for g in grids.values())
    bar = tqdm(total=total, desc="tuning HoughCircles", file=sys.stderr, disable=not progress)
    for method, grid in grids.items():
        scored = []
        for dp, p1, p2 in grid:
            h = _Hough(cfg, method, dp, p1, p2)
            r = _evaluate(h, tune_vis, tune_empty, mm)
            ok = r["false"] <= 0.05
            err = r["mean"] if math.isfinite(r["mean"]) else 1e9
            # fair tuning: most detections (without gross errors) with few false detections
            key = (ok, r["detected"] - r["gross"] - (0 if ok else r["false"]), -err)
            scored.append((key, h))
            bar.update(1)
        scored.sort(key=lambda kv: kv[0], reverse=True)
        best.append(scored[0][1])
    bar.close()
    return [(h, {}) for h in best]


def _fmt(v: float, spec: str = "6.3f") -> str:
    return " " * (int(spec.split(".")[0]) - 1) + "-" if not math.isfinite(v) else format(v, spec)


@guarded
def _bench(args: argparse.Namespace) -> int:
    cfg = load_config(args.config)
    if args.frames < 10:
        raise CliError(f"--frames: expected >= 10, got {args.frames}")
    cv2.setNumThreads(1)
    progress = not args.no_progress and sys.stderr.isatty()
    us, seg0 = cfg.ultrasound, cfg.segmentation
    mm = us.pixel_spacing * 1e3
    radius = cfg.geometry.sheath_radius
    load0 = os.getloadavg()
    t_start = time.perf_counter()
    renderer = UltrasoundRenderer(us, radius, seed=args.seed)
    vis = _frames(cfg, renderer, args.frames, args.seed + 1, True)
    empty = _frames(cfg, renderer, args.frames, args.seed + 2, False)
    print(f"rads bench segmentation: {args.frames} synthetic frames with the sheath + {args.frames} "
          f"without, {us.width_px}x{us.height_px} px at {mm:g} mm/px, sheath radius "
          f"{radius / us.pixel_spacing:.1f} px, seed {args.seed}, OpenCV threads 1, "
          f"load average {load0[0]:.2f}")

    def run(seg_cfg: Any, frames: list, window_noise: float | None = None, desc: str = "") -> list:
        out = []
        rng = np.random.default_rng(1234)
        for i, (img, truth) in enumerate(tqdm(frames, desc=desc, file=sys.stderr, disable=not progress, leave=False)):
            win = None
            if window_noise is not None:
                win = truth.tip_px + rng.normal(0.0, window_noise / us.pixel_spacing, 2)
            c0 = time.thread_time()
            det = segment_tip(img, seg_cfg, us, radius, window_center_px=win, seed=i)
            out.append((det, time.thread_time() - c0))
        return out

    # (a) sweep against a very-high-iteration reference and against the truth -----------
    # the sweep runs every iteration (no early stop), as the paper's Fig. 5b does
    seg_sweep = dataclasses.replace(seg0, early_stop=0.0)
    ref_cfg = dataclasses.replace(seg_sweep, iterations=args.reference_iterations)
    ref = run(ref_cfg, vis, desc=f"reference {args.reference_iterations} it")
    print()
    print(f"(a) error and detection vs RANSAC iterations (reference: {args.reference_iterations} "
          f"iterations; Fig. 5b)")
    print("  'raw' = the best RANSAC circle before the least-squares refinement (what Fig. 5b "
          "measures); the refined result is what rads reports")
    print(f"{'iterations':>10} {'detected':>9} {'raw vs ref':>11} {'raw p95':>8} {'vs ref mean':>12} "
          f"{'vs ref p95':>11} {'vs truth mean':>14} {'vs truth p95':>13} {'false det':>10} {'time p50':>9}")
    print(f"{'':>10} {'%':>9} {'mm':>11} {'mm':>8} {'mm':>12} {'mm':>11} {'mm':>14} {'mm':>13} {'%':>10} {'ms':>9}")
    sweep = sorted(set(SWEEP) | {seg0.iterations}) if not args.iterations else args.iterations
    results: dict[int, dict[str, Any]] = {}
    for n in sweep:
        c = dataclasses.replace(seg_sweep, iterations=n)
        dets = run(c, vis, desc=f"{n} it")
        fdet = run(c, empty, desc=f"{n} it, empty")
        e_ref, e_raw, e_true, times = [], [], [], []
        for (d, _), (dr, _), (_, truth) in zip(dets, ref, vis, strict=True):
            times.append(d.timings["total"])
            if d.found:
                e_true.append(math.hypot(d.x_px - truth.tip_px[0], d.y_px - truth.tip_px[1]) * mm)
                if dr.found:
                    e_ref.append(math.hypot(d.x_px - dr.x_px, d.y_px - dr.y_px) * mm)
                    if d.ransac_px is not None and dr.ransac_px is not None:
                        e_raw.append(math.hypot(d.ransac_px[0] - dr.ransac_px[0],
                                                d.ransac_px[1] - dr.ransac_px[1]) * mm)
        det_rate = sum(d.found for d, _ in dets) / len(dets)
        false = sum(d.found for d, _ in fdet) / len(fdet)
        results[n] = {"det": det_rate, "false": false, "mean": _mean(e_true), "p95": _pct(e_true, 95)}
        print(f"{n:>10d} {100 * det_rate:>9.1f} {_fmt(_mean(e_raw), '11.3f')} {_fmt(_pct(e_raw, 95), '8.3f')} "
              f"{_fmt(_mean(e_ref), '12.3f')} {_fmt(_pct(e_ref, 95), '11.3f')} "
              f"{_fmt(_mean(e_true), '14.3f')} {_fmt(_pct(e_true, 95), '13.3f')} {100 * false:>10.1f} "
              f"{_pct(times, 50) * 1e3:>9.2f}")
    ref_found = [d for d, _ in ref if d.found]
    e_ref_true = [math.hypot(d.x_px - t.tip_px[0], d.y_px - t.tip_px[1]) * mm
                  for (d, _), (_, t) in zip(ref, vis, strict=True) if d.found]
    print(f"{'reference':>10} {100 * len(ref_found) / len(ref):>9.1f} {'':>11} {'':>8} {'':>12} {'':>11} "
          f"{_fmt(_mean(e_ref_true), '14.3f')} {_fmt(_pct(e_ref_true, 95), '13.3f')}")

    # (b) stage timing at the configured iterations --------------------------------------
    n0 = seg0.iterations
    reps = max(1, args.repeat)
    stages = ("blur", "edges", "ransac", "refine", "total")

    def timed(frames: list, window_noise: float | None, desc: str) -> tuple[list, dict[str, np.ndarray], np.ndarray]:
        """Run ``reps`` times; per frame keep the first run's result and the fastest time."""
        runs = [run(seg0, frames, window_noise=window_noise, desc=f"{desc} {k + 1}/{reps}")
                for k in range(reps)]
        first = runs[0]
        best = {st: np.min([[d.timings[st] for d, _ in rr] for rr in runs], axis=0) * 1e3
                for st in stages}
        cpu = np.min([[c for _, c in rr] for rr in runs], axis=0) * 1e3
        return first, best, cpu

    full, full_b, full_c = timed(vis, None, "timing, full frame")
    full_e, fe_b, _ = timed(empty, None, "timing, no sheath")
    win, win_b, win_c = timed(vis, 0.3e-3, "timing, window")
    print()
    print(f"(b) time per frame at {n0} iterations [ms], wall clock, each frame's fastest of {reps} "
          f"runs (filters out other processes' interference; full frame: {len(full)} frames with the "
          f"sheath; window: centre = truth + 0.3 mm noise)")
    print(f"{'stage':>10} {'full p50':>9} {'full p99':>9} {'window p50':>11} {'window p99':>11} "
          f"{'no-sheath p50':>14} {'no-sheath p99':>14}")
    for stage in stages:
        f, w, fe = full_b[stage], win_b[stage], fe_b[stage]
        print(f"{stage:>10} {_pct(f, 50):>9.3f} {_pct(f, 99):>9.3f} {_pct(w, 50):>11.3f} "
              f"{_pct(w, 99):>11.3f} {_pct(fe, 50):>14.3f} {_pct(fe, 99):>14.3f}")
    print(f"{'total cpu':>10} {_pct(full_c, 50):>9.3f} {_pct(full_c, 99):>9.3f} {_pct(win_c, 50):>11.3f} "
          f"{_pct(win_c, 99):>11.3f}")
    first_tot = [d.timings["total"] * 1e3 for d, _ in full]
    print(f"{'1st run':>10} {_pct(first_tot, 50):>9.3f} {_pct(first_tot, 99):>9.3f}   (total, single run, as is)")
    win_found = sum(d.found for d, _ in win) / len(win)
    win_used = sum(d.window for d, _ in win) / len(win)
    print(f"window: detected {100 * win_found:.1f} %, answered from the window {100 * win_used:.1f} %")

    # (c) alternatives on the same frames -------------------------------------------------
    print()
    print("(c) methods on the same frames (times over all frames, with and without the sheath; "
          "rads spends more on frames without it: all hypotheses, plus a wide-radius search "
          "that tells 'radius out of band' from 'no consensus')")
    rows: list[tuple[str, dict[str, Any]]] = []

    def ours(c: Any) -> Callable[[np.ndarray], tuple[float, float] | None]:
        counter = iter(range(10**9))

        def f(img: np.ndarray) -> tuple[float, float] | None:
            d = segment_tip(img, c, us, radius, seed=next(counter))
            return (d.x_px, d.y_px) if d.found else None  # type: ignore[return-value]

        return f

    rows.append((f"RANSAC local sampling, {n0} it (rads)", _evaluate(ours(seg0), vis, empty, mm)))
    rows.append((f"RANSAC uniform sampling, {n0} it (paper)",
                 _evaluate(ours(dataclasses.replace(seg0, sampling="uniform")), vis, empty, mm)))
    if not args.no_hough:
        tune_n = max(10, args.tune_frames)
        tune_vis = _frames(cfg, renderer, tune_n, args.seed + 101, True)
        tune_empty = _frames(cfg, renderer, tune_n, args.seed + 102, False)
        for h, _ in _tune_hough(cfg, tune_vis, tune_empty, mm, progress):
            rows.append((f"cv2.HoughCircles {h.label()}", _evaluate(h, vis, empty, mm)))
    print(f"{'method':<52} {'err mean':>9} {'err p95':>8} {'detected':>9} {'false det':>10} "
          f"{'>1 mm':>6} {'p50':>6} {'p99':>6} {'cpu p50':>8} {'cpu p99':>8}")
    print(f"{'':<52} {'mm':>9} {'mm':>8} {'%':>9} {'%':>10} {'%':>6} {'ms':>6} {'ms':>6} {'ms':>8} {'ms':>8}")
    for name, r in rows:
        print(f"{name:<52} {_fmt(r['mean'], '9.3f')} {_fmt(r['p95'], '8.3f')} {100 * r['detected']:>9.1f} "
              f"{100 * r['false']:>10.1f} {100 * r['gross']:>6.1f} {r['wall50']:>6.2f} {r['wall99']:>6.2f} "
              f"{r['cpu50']:>8.2f} {r['cpu99']:>8.2f}")

    # (d) synthetic frame rendering (the simulator renders one frame per 40 ms cycle) ---------
    rng_r = np.random.default_rng(args.seed + 7)
    render_t: list[float] = []
    for k in range(max(reps * len(vis) // 2, 50)):
        tip = rng_r.uniform(-cfg.limits.position_max, cfg.limits.position_max, 2)
        t0 = time.perf_counter()
        renderer.render(tip, rng=rng_r, speed_m_s=rng_r.uniform(0, 0.02, 2), out_of_plane_m=0.0002 * (k % 3))
        render_t.append((time.perf_counter() - t0) * 1e3)
    print()
    print(f"(d) UltrasoundRenderer.render: p50 {_pct(render_t, 50):.3f} ms, p99 {_pct(render_t, 99):.3f} ms "
          f"over {len(render_t)} frames ({us.width_px}x{us.height_px}, clutter on)")

    # targets -------------------------------------------------------------------------------
    r0 = results.get(n0) or {"det": math.nan, "false": math.nan, "mean": math.nan, "p95": math.nan}
    tot = full_b["total"]
    checks = [
        ("mean error <= 0.10 mm", r0["mean"], r0["mean"] <= 0.10),
        ("p95 error <= 0.25 mm", r0["p95"], r0["p95"] <= 0.25),
        ("detection >= 99 %", 100 * r0["det"], r0["det"] >= 0.99),
        ("false detection <= 1 %", 100 * r0["false"], r0["false"] <= 0.01),
        ("full-frame p50 <= 3 ms", _pct(tot, 50), _pct(tot, 50) <= 3.0),
        ("full-frame p99 <= 6 ms", _pct(tot, 99), _pct(tot, 99) <= 6.0),
    ]
    if len(rows) > 2:
        hough = rows[2:]
        ours_r = rows[0][1]
        beat_err = all(ours_r["mean"] < r["mean"] or not math.isfinite(r["mean"]) for _, r in hough)
        beat_false = all(ours_r["false"] <= r["false"] for _, r in hough)
        checks.append(("error below HoughCircles", ours_r["mean"], beat_err))
        checks.append(("false detections <= HoughCircles", 100 * ours_r["false"], beat_false))
    print()
    print(f"targets at {n0} iterations:")
    for name, value, ok in checks:
        print(f"  {'met ' if ok else 'MISS'}  {name:<36} measured {value:.3f}")
    load1 = os.getloadavg()
    print(f"run time {time.perf_counter() - t_start:.1f} s; load average {load0[0]:.2f} -> {load1[0]:.2f} "
          f"on {os.cpu_count()} cores (timings inflate under load)")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``rads bench segmentation``."""
    p = sub.add_parser("segmentation", help="tip segmentation accuracy, detection and speed vs HoughCircles")
    p.add_argument("--frames", type=int, default=200, metavar="N",
                   help="frames with the sheath (and as many without) (default 200)")
    p.add_argument("--reference-iterations", type=int, default=20000, metavar="N",
                   help="iterations of the reference run (default 20000)")
    p.add_argument("--iterations", type=int, nargs="+", default=None, metavar="N",
                   help=f"iteration counts of the sweep (default {' '.join(map(str, SWEEP))})")
    p.add_argument("--tune-frames", type=int, default=40, metavar="N",
                   help="frames (with and without the sheath) to tune HoughCircles on (default 40)")
    p.add_argument("--repeat", type=int, default=3, metavar="R",
                   help="timing runs per frame; the fastest counts (default 3)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-hough", action="store_true", help="skip the HoughCircles comparison")
    p.add_argument("--no-progress", action="store_true", help="no progress bars on stderr")
    add_config_argument(p)
    p.set_defaults(func=_bench)


