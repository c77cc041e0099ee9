"""``rads soak --minutes M``: a long run of the full loop on the simulator (issue 7 benchmark).

The control loop (:class:`server.loop.ControlService`) runs on D's simulator with rendered
ultrasound frames (or ``--no-images``) on a simulated clock, as fast as the machine allows,
for ``M`` simulated minutes while a seeded random operator sends commands (desired points,
valve compensation on/off, forbidden regions, limits, circle trajectories, hold/start and
the odd e-stop + reset). Printed per run:

* memory growth: resident set size (``/proc/self/status`` VmRSS) and, with
  ``--tracemalloc``, the traced Python heap, from the end of the first simulated minute
  (after warm-up) to the end;
* error drift: median |true tip - reference| per simulated minute while tracking (first
  and last minute, worst minute, least-squares slope);
* deadline misses in simulated time: every cycle starts at its deadline ``t_0 + k T_s`` by
  construction, so a miss is a cycle whose own CPU time (``time.thread_time``: loop plus
  the simulator it calls) exceeded T_s -- on the real clock it would have overrun whatever
  the machine load; the loop's wall-clock stage timer is printed too (it also counts the
  time other processes held the CPU);
* exceptions: cycles that ended in the catch-all ``exception`` fault, drive faults, loop
  events about exceptions, and exceptions escaping ``run_steps``.

Targets (issue 7): 60 simulated minutes with no exception, no deadline miss and less than
20 MB memory growth; the exit code is 0 when they are met, 1 otherwise. Misses in the first
simulated second (the simulator builds its renderer and the first frame is searched whole)
are printed but not counted against the target.
"""

from __future__ import annotations

import argparse
import gc
import math
import sys
import time
from typing import Any

import numpy as np

from ._common import CliError, add_config_argument, guarded, load_config

GROWTH_LIMIT_MB = 20.0


def register(subparsers: Any) -> None:
    """Add ``rads soak``."""
    p = subparsers.add_parser("soak", help="long simulated run with random operator commands (benchmark)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_config_argument(p)
    p.add_argument("--minutes", type=float, default=60.0, metavar="M",
                   help="simulated minutes (default 60)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="seed of world and operator")
    img = p.add_mutually_exclusive_group()
    img.add_argument("--images", dest="images", action="store_true", default=True,
                     help="render ultrasound frames and segment them (default)")
    img.add_argument("--no-images", dest="images", action="store_false",
                     help="noisy positions instead of images (fast)")
    p.add_argument("--command-every", type=float, default=8.0, metavar="S",
                   help="mean simulated seconds between operator commands (default 8)")
    p.add_argument("--tracemalloc", action="store_true",
                   help="also trace the Python heap from minute 1 (shows the top growth sites; "
                   "slows every allocation, so the CPU times after minute 1 are inflated)")
    p.add_argument("--record", metavar="DIR", default=None,
                   help="record the session (G's HDF5 recorder) into DIR while soaking")
    p.add_argument("--controller", default="mpc", choices=("mpc", "mpc-no-preview", "pid"))
    p.set_defaults(func=_run)


def rss_mb() -> float:
    """Resident set size of this process [MB] (Linux ``/proc``; NaN elsewhere)."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return float(line.split()[1]) / 1024.0
    except OSError:
        pass
    return math.nan


class Operator:
    """A seeded random operator: one command every ``every`` s on average (exponential)."""

    def __init__(self, service: Any, cfg: Any, rng: np.random.Generator, every: float) -> None:
        self.svc, self.cfg, self.rng, self.every = service, cfg, rng, float(every)
        self.next_t = float(rng.exponential(every))
        self.sent = 0
        self.rejected = 0
        self.kinds: dict[str, int] = {}
        self._regions: list[str] = []

    def _submit(self, cmd: Any) -> Any:
        res = self.svc.submit(cmd)
        self.sent += 1
        name = type(cmd).__name__
        self.kinds[name] = self.kinds.get(name, 0) + 1
        if not res.accepted:
            self.rejected += 1
        return res

    def step(self, t: float, mode: str) -> None:
        """Maybe send a command at simulated time ``t`` [s]."""
        from server import commands as c

        if t < self.next_t:
            return
        self.next_t = t + float(self.rng.exponential(self.every))
        rng, pmax = self.rng, self.cfg.limits.position_max
        if mode in ("estop", "fault"):
            self._submit(c.Reset(source="soak"))
            self._submit(c.Start(source="soak"))
            return
        if mode in ("idle", "hold"):
            self._submit(c.Start(source="soak"))
            return
        r = rng.random()
        valve = self.svc.settings.valve_enabled
        span = (0.3 if valve else 0.6) * pmax
        if r < 0.35:
            self._submit(c.SetDesired(float(rng.uniform(-span, span)), float(rng.uniform(-span, span))))
        elif r < 0.45:
            self._submit(c.SetValveCompensation(not valve))
        elif r < 0.55:
            if valve:
                self._submit(c.SetValveCompensation(False))
            rad = float(rng.uniform(2e-3, 6e-3))
            self._submit(c.SetTrajectory("circle", radius=rad, speed=float(rng.uniform(1e-3, 5e-3))))
        elif r < 0.65 and len(self._regions) < 3:
            side = float(rng.choice([-1.0, 1.0]))
            x0, x1 = sorted((side * 0.75 * pmax, side * 1.1 * pmax))
            y0 = float(rng.uniform(-pmax, 0.3 * pmax))
            res = self._submit(c.AddRegion(((x0, y0), (x1, y0), (x1, y0 + 0.6 * pmax), (x0, y0 + 0.6 * pmax))))
            if res.accepted and res.region_id:
                self._regions.append(res.region_id)
        elif r < 0.72 and self._regions:
            self._submit(c.RemoveRegion(self._regions.pop(0)))
        elif r < 0.8:
            self._submit(c.SetLimits(float(rng.uniform(0.7, 1.0)) * pmax,
                                     float(rng.uniform(0.5, 1.0)) * self.cfg.limits.speed_max))
        elif r < 0.9:
            self._submit(c.Hold(source="soak"))
        elif r < 0.95:
            self._submit(c.SetTrajectory("none"))
        else:
            self._submit(c.EStop(source="soak"))


@guarded
def _run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from rads_core.config import replace
    from server.clock import SimClock
    from server.service import build_service

    if not args.minutes > 0:
        raise CliError(f"--minutes: must be > 0, got {args.minutes}")
    if not args.command_every > 0:
        raise CliError(f"--command-every: must be > 0 s, got {args.command_every}")
    cfg = replace(load_config(args.config), plant={"use_images": bool(args.images)})
    period = cfg.loop.period
    n = int(round(args.minutes * 60.0 / period))
    per_min = int(round(60.0 / period))
    service, backend = build_service(cfg, "sim", clock=SimClock(), seed=args.seed,
                                     controller=args.controller)
    recorder = None
    if args.record:
        from server.recording.writer import SessionRecorder, new_recording_path

        recorder = SessionRecorder(new_recording_path(args.record, prefix="soak"), cfg,
                                   metadata={"experiment": "soak", "seed": args.seed})
        service.recorder = recorder
    op = Operator(service, cfg, np.random.default_rng([args.seed, 99]), args.command_every)
    service.submit(__import__("server.commands", fromlist=["Start"]).Start(source="soak"))

    totals = np.zeros(n)
    cpu = np.zeros(n)
    errors_by_min: list[list[float]] = [[] for _ in range(int(math.ceil(n / per_min)))]
    modes: dict[str, int] = {}
    escaped: list[str] = []
    exc_events: set[str] = set()
    rss: list[float] = []
    traced: list[float] = []
    tracer: Any = None
    if args.tracemalloc:
        import tracemalloc

        tracer = tracemalloc

    bar = tqdm(total=n, desc="soak", unit="cycle", file=sys.stderr, unit_scale=True,
               leave=False, disable=None, mininterval=1.0)
    t_wall = time.perf_counter()
    snap0 = None
    k = 0
    try:
        for k in range(n):
            c0 = time.thread_time()
            try:
                snap = service.run_steps(1)
            except Exception as exc:  # noqa: BLE001 - counted, the soak goes on
                escaped.append(f"cycle {k}: {type(exc).__name__}: {exc}")
                continue
            cpu[k] = (time.thread_time() - c0) * 1e3
            if snap0 is None:
                snap0 = snap
            t = snap.t - snap0.t
            totals[k] = float(snap.loop_stats.stage_ms.get("total", 0.0))
            modes[snap.mode] = modes.get(snap.mode, 0) + 1
            if snap.mode == "tracking" and snap.truth:
                tip = np.asarray(snap.truth["tip"], float)[:2]
                errors_by_min[k // per_min].append(float(np.hypot(*(tip - np.asarray(snap.reference)))))
            for ev in snap.events:
                if ("exception" in ev or "loop thread" in ev or "failed" in ev) and ev not in exc_events:
                    exc_events.add(ev)
            op.step(t, snap.mode)
            if (k + 1) % per_min == 0 or k == n - 1:
                gc.collect()
                rss.append(rss_mb())
                if tracer is not None:
                    if not tracer.is_tracing():
                        tracer.start(1)
                    traced.append(tracer.get_traced_memory()[0] / 2**20)
                    if len(traced) == 1:
                        base_snapshot = tracer.take_snapshot()
            bar.update(1)
    except KeyboardInterrupt:
        print(f"interrupted after {k} cycles", file=sys.stderr)
    finally:
        bar.close()
        wall = time.perf_counter() - t_wall
        final = service.snapshot()
        service.close()
        backend.close()
        if recorder is not None:
            rstats = recorder.close()
    ran = k + 1
    totals = totals[:ran]
    cpu = cpu[:ran]

    # --- figures
    transitions = list(service.supervisor.transitions)
    exc_faults = [tr for tr in transitions if tr.cause == "exception"]
    drive_faults = [tr for tr in transitions if tr.cause == "drive"]
    misses_wall = int(np.count_nonzero(totals > period * 1e3))
    misses = int(np.count_nonzero(cpu > period * 1e3))
    warm = int(round(1.0 / period))  # the first second: renderer set-up, first full-frame search
    misses_warm = int(np.count_nonzero(cpu[:warm] > period * 1e3))
    med = [float(np.median(e)) * 1e3 if e else math.nan for e in errors_by_min[: max(1, ran // per_min)]]
    good = [(i, m) for i, m in enumerate(med) if math.isfinite(m)]
    slope = float(np.polyfit([i for i, _ in good], [m for _, m in good], 1)[0]) if len(good) >= 2 else 0.0
    growth_rss = (rss[-1] - rss[0]) if len(rss) >= 2 else 0.0
    growth_traced = (traced[-1] - traced[0]) if len(traced) >= 2 else math.nan
    sim_min = ran * period / 60.0
    total_modes = sum(modes.values()) or 1
    lines = [
        f"simulated        {sim_min:.1f} min ({ran} cycles, {'images' if args.images else 'positions'}, "
        f"seed {args.seed}) in {wall:.0f} s wall ({sim_min * 60 / max(wall, 1e-9):.1f}x real time)",
        f"memory           RSS {rss[0] if rss else math.nan:.1f} -> {rss[-1] if rss else math.nan:.1f} MB "
        f"({growth_rss:+.1f} MB after the first minute; limit {GROWTH_LIMIT_MB:.0f} MB)"
        + (f"; traced Python heap {growth_traced:+.2f} MB" if traced else ""),
        f"error drift      median |tip - reference| minute 1: {med[0]:.3f} mm, last: {med[-1]:.3f} mm, "
        f"worst minute {max((m for _, m in good), default=math.nan):.3f} mm, slope {slope:+.4f} mm/min",
        f"deadline misses  {misses} cycles needing more than T_s = {period * 1e3:.0f} ms of CPU "
        f"({misses_warm} of them in the first second) "
        f"(thread time per cycle p50 {np.percentile(cpu, 50):.2f} ms, p99 {np.percentile(cpu, 99):.2f} ms, "
        f"max {cpu.max():.2f} ms); wall clock: {misses_wall} over T_s (loop's own stage timer p50 "
        f"{np.percentile(totals, 50):.2f} ms, p99 {np.percentile(totals, 99):.2f} ms, max {totals.max():.2f} ms;"
        " includes time this process was not scheduled)",
        f"exceptions       {len(exc_faults) + len(escaped)} (exception faults {len(exc_faults)}, escaped "
        f"{len(escaped)}); drive faults {len(drive_faults)}; exception events {len(exc_events)}",
        "modes            " + ", ".join(f"{m} {100 * c / total_modes:.1f} %" for m, c in sorted(modes.items())),
        f"operator         {op.sent} commands ({op.rejected} rejected): "
        + ", ".join(f"{k_} {v}" for k_, v in sorted(op.kinds.items())),
        f"clamps           {dict(final.clamp_counts)}",
    ]
    if recorder is not None:
        lines.append(f"recording        {recorder.path}: {rstats.rows} rows, {rstats.frames} frames, "
                     f"dropped {rstats.dropped_records}")
    ok = (not exc_faults and not escaped and misses - misses_warm == 0 and growth_rss < GROWTH_LIMIT_MB)
    lines.append("targets          " + ("met" if ok else "NOT met") + " (no exception, no deadline miss "
                 f"after the first second, growth < {GROWTH_LIMIT_MB:.0f} MB)")
    print("\n".join(lines))
    over = np.flatnonzero(cpu > period * 1e3)
    if over.size:
        print("  cycles over T_s (CPU): " + ", ".join(
            f"{i} (t={i * period:.1f} s, {cpu[i]:.1f} ms)" for i in over[:8]))
    for tr in exc_faults[:5]:
        print(f"  exception at t={tr.t:.2f} s: {tr.message}")
    for e in escaped[:5]:
        print(f"  escaped: {e}")
    if tracer is not None and traced:
        top = tracer.take_snapshot().compare_to(base_snapshot, "lineno")[:5]
        print("top heap growth since minute 1:")
        for stat in top:
            print(f"  {stat}")
        tracer.stop()
    return 0 if ok else 1
