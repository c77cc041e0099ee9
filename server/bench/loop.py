"""``rads bench loop``: per-stage and whole-cycle time of the control loop, images on.

Runs the real :class:`server.loop.ControlService` cycle (segmentation, EKF, MPC, clamp,
hysteresis, actuation, snapshot) on the simulator tracking the valve motion, and prints
p50/p99 of every stage and of the whole cycle. The ``frame`` stage includes the
*simulator's* rendering of the synthetic B-mode frame (on hardware it is the grabber's
newest-frame hand-over), so the table also gives the cycle without it — the time the loop
itself needs. ``--realtime`` runs the loop thread on the monotonic clock instead (fixed
rate on absolute deadlines) and adds the period jitter and overruns.

Figures depend on the machine load (the development machine has 2 shared cores).
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

import numpy as np

from server.bench._report import summary, write_json
from server.cli._common import CliError, add_config_argument, guarded, load_config


def run_bench(cfg: Any, *, cycles: int, seed: int, controller: str, images: bool,
              realtime: bool, case: str = "ahv") -> dict[str, Any]:
    """Run the loop and return the timing figures (milliseconds)."""
    from rads_core.config import replace
    from server.backends import build_sim_backend
    from server.clock import MonotonicClock, SimClock
    from server.commands import SetDesired, SetTrajectory, SetValveCompensation, Start
    from server.loop import STAGES, ControlService

    cfg = replace(cfg, plant={"use_images": images})
    clock: Any = MonotonicClock() if realtime else SimClock()
    be = build_sim_backend(cfg, clock, seed)
    stage: dict[str, list[float]] = {s: [] for s in STAGES}
    seg_sub: dict[str, list[float]] = {}
    modes: list[str] = []

    last_index = [-1]

    def collect(snap: Any) -> None:
        for k, v in snap.loop_stats.stage_ms.items():
            stage.setdefault(k, []).append(v)
        det, frame = snap.detection, snap.frame
        if det is not None and frame is not None and frame.index != last_index[0]:
            last_index[0] = frame.index
            for k, v in (det.timings or {}).items():
                seg_sub.setdefault(k, []).append(v * 1e3)
        modes.append(snap.mode)

    svc = ControlService(cfg, be.actuators, be.frames, clock=clock, beats=be.beats,
                         controller=controller, truth=be.truth)
    svc.submit(SetValveCompensation(case == "ahv"))
    if case == "ahv":
        svc.submit(SetDesired(0.0, 0.0))
    else:
        svc.submit(SetTrajectory("circle", radius=0.006, speed=0.002))
    svc.submit(Start(source="bench"))
    warm = 10
    if not realtime:
        svc.run_steps(warm)
    svc.add_listener(collect)
    t0 = time.perf_counter()
    if realtime:
        svc.start()
        try:
            while len(modes) < cycles:
                time.sleep(0.05)
        finally:
            svc.stop()
    else:
        svc.run_steps(cycles)
    wall = time.perf_counter() - t0
    snap = svc.snapshot()
    be.close()
    total = np.asarray(stage["total"], dtype=float)
    frame = np.asarray(stage["frame"], dtype=float)
    n = min(total.size, frame.size)
    loop_only = total[:n] - frame[:n]
    out: dict[str, Any] = {
        "cycles": int(total.size),
        "images": images,
        "controller": controller,
        "case": case,
        "clock": "monotonic (loop thread)" if realtime else "simulated (run_steps)",
        "stages_ms": {k: summary(v, finite_only=True) for k, v in stage.items() if k != "total"},
        "segmentation_sub_ms": {k: summary(v, finite_only=True) for k, v in seg_sub.items()},
        "cycle_ms": summary(total, with_max=True, finite_only=True),
        "cycle_without_sim_frame_ms": summary(loop_only, with_max=True, finite_only=True),
        "tracking_fraction": float(np.mean([m == "tracking" for m in modes])) if modes else 0.0,
        "wall_s": wall,
    }
    if realtime:
        st = snap.loop_stats
        out["realtime"] = {"rate_hz": st.rate, "jitter_p99_ms": st.jitter_p99 * 1e3,
                           "overruns": st.overruns, "period_p50_ms": st.period_p50 * 1e3}
    return out


def _table(res: dict[str, Any]) -> str:
    lines = [f"rads bench loop: {res['cycles']} cycles, {res['case']}, controller "
             f"{res['controller']}, images {'on' if res['images'] else 'off'}, {res['clock']}",
             f"{'stage':<26} {'p50 [ms]':>9} {'p99 [ms]':>9}"]
    for k, v in res["stages_ms"].items():
        lines.append(f"  {k:<24} {v['p50']:>9.3f} {v['p99']:>9.3f}")
        if k == "segmentation":
            for sk, sv in res["segmentation_sub_ms"].items():
                lines.append(f"    {sk:<22} {sv['p50']:>9.3f} {sv['p99']:>9.3f}")
    c, lo = res["cycle_ms"], res["cycle_without_sim_frame_ms"]
    lines.append(f"{'whole cycle':<26} {c['p50']:>9.3f} {c['p99']:>9.3f}   (max {c['max']:.2f})")
    lines.append(f"{'cycle w/o sim rendering':<26} {lo['p50']:>9.3f} {lo['p99']:>9.3f}   "
                 f"(max {lo['max']:.2f}; target p99 <= 10 ms)")
    if "realtime" in res:
        r = res["realtime"]
        lines.append(f"real time: rate {r['rate_hz']:.2f} Hz, period p50 {r['period_p50_ms']:.3f} ms, "
                     f"start jitter p99 {r['jitter_p99_ms']:.3f} ms, overruns {r['overruns']}")
    lines.append(f"tracking {res['tracking_fraction'] * 100:.0f}% of cycles; wall {res['wall_s']:.1f} s")
    return "\n".join(lines)


@guarded
def _run(args: argparse.Namespace) -> int:
    if args.cycles < 10:
        raise CliError(f"--cycles: must be >= 10, got {args.cycles}")
    cfg = load_config(args.config)
    res = run_bench(cfg, cycles=args.cycles, seed=args.seed, controller=args.controller,
                    images=args.images, realtime=args.realtime, case=args.case)
    # with --json - the JSON alone goes to stdout, the table to stderr
    print(_table(res), file=sys.stderr if args.json == "-" else sys.stdout)
    if args.json:
        write_json(res, args.json)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``rads bench loop``."""
    p = sub.add_parser("loop", help="per-stage and whole-cycle time of the control loop")
    add_config_argument(p)
    p.add_argument("--cycles", type=int, default=500, help="cycles to time (default 500)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--controller", choices=("mpc", "mpc-no-preview", "pid"), default="mpc")
    p.add_argument("--case", choices=("ahv", "circle"), default="ahv",
                   help="what the loop tracks (default ahv: the fastest motion)")
    img = p.add_mutually_exclusive_group()
    img.add_argument("--images", dest="images", action="store_true", default=True,
                     help="render + segment ultrasound frames (default)")
    img.add_argument("--no-images", dest="images", action="store_false")
    p.add_argument("--realtime", action="store_true",
                   help="run the loop thread on the monotonic clock (fixed rate, jitter)")
    p.add_argument("--json", metavar="OUT", default=None, help="also write JSON ('-': stdout)")
    p.set_defaults(func=_run)
