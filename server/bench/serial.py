"""``rads bench serial``: what the Elmo drives and the OpenIGTLink bridge cost the loop.

1. Drives: the real :class:`~server.hardware.backend.ElmoActuators` against three
   :class:`~server.hardware.fake_elmo.FakeElmoDrive` on ptys (both sides in this process), one
   cycle = ``servo_jp`` (a new setpoint on every axis: ``PA=..; BG;``) + ``measured_jp``
   (``PX;``). Printed: p50/p99/max of the cycle [ms], transactions and bytes per axis per
   cycle, and the wire time those bytes need at the configured baud (8N1, full duplex: the
   echo and the replies come back while later characters go out, so the larger direction
   counts) -- the figure that decides whether a baud rate fits the 40 ms period. A pty has
   no baud rate, so the measured cycle excludes the wire time; on hardware add it.
2. OpenIGTLink: the cost of :meth:`server.igtl.IgtlBridge.publish` in the loop thread
   without a client and with a pyigtl client connected, and how many TRANSFORM/IMAGE
   messages a client received at the loop rate.

3. ``--loop S``: the whole control loop in real time for ``S`` seconds on ``--backend
   fake-serial`` (rendered + segmented frames), tracking the 6 mm / 2 mm/s circle: loop rate,
   jitter, cycle and ``actuate`` stage p50/p99 and the error against the true tip (after 2 s).

Timings on a shared machine vary; the load average is printed with them.
"""

from __future__ import annotations

import argparse
import os
import time
from typing import Any

import numpy as np

from rads_core.config import replace
from server.bench._report import summary, write_json
from server.cli._common import add_config_argument, guarded, load_config


def _pct(values: list[float]) -> dict[str, float]:
    return summary(values, scale=1e3, suffix="_ms", with_max=True)


def bench_drives(cfg: Any, cycles: int) -> dict[str, Any]:
    """Cycle time of the driver against fake drives on ptys."""
    from server.hardware.backend import open_fake_rig

    act, fakes = open_fake_rig(replace(cfg, hardware={"timeout": max(cfg.hardware.timeout, 0.5)}))
    try:
        act.enable()
        for d in act.drives:
            d.transactions = d.bytes_in = d.bytes_out = 0
        times: list[float] = []
        for k in range(cycles):
            q = np.array([0.2 * np.sin(0.05 * k), 0.2 * np.cos(0.05 * k), 0.002 * np.sin(0.02 * k)])
            t0 = time.perf_counter()
            act.servo_jp(q)
            act.measured_jp()
            times.append(time.perf_counter() - t0)
        per_axis_out = max(d.bytes_out for d in act.drives) / cycles
        per_axis_in = max(d.bytes_in for d in act.drives) / cycles
        tx = max(d.transactions for d in act.drives) / cycles
    finally:
        act.close()
        for f in fakes:
            f.close()
    wire_ms = max(per_axis_out, per_axis_in) * 10.0 / cfg.hardware.baud * 1e3
    return {"cycles": cycles, **_pct(times), "transactions_per_axis_cycle": tx,
            "bytes_out_per_axis_cycle": per_axis_out, "bytes_in_per_axis_cycle": per_axis_in,
            "baud": cfg.hardware.baud, "wire_ms_per_cycle_at_baud": wire_ms,
            "wire_ms_per_cycle_at_115200": max(per_axis_out, per_axis_in) * 10.0 / 115200 * 1e3}


def bench_igtl(cfg: Any, cycles: int, period: float) -> dict[str, Any]:
    """publish() cost with and without a client; messages received at the loop rate."""
    import pyigtl

    from rads_core.hardware import Frame
    from rads_core.kinematics import SheathGeometry
    from server.igtl import IgtlBridge

    bridge = IgtlBridge(cfg.igtl, cfg.ultrasound, SheathGeometry.from_config(cfg.geometry), port=0)
    img = np.random.default_rng(0).integers(0, 256, (cfg.ultrasound.height_px, cfg.ultrasound.width_px), dtype=np.uint8)
    out: dict[str, Any] = {}
    try:
        no_client: list[float] = []
        for k in range(cycles):
            t0 = time.perf_counter()
            bridge.publish((0.001 * np.sin(0.1 * k), 0.0), Frame(img, 0.0, k))
            no_client.append(time.perf_counter() - t0)
        out["publish_no_client"] = _pct(no_client)
        client = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=bridge.port)
        deadline = time.monotonic() + 5.0
        while not bridge.connected and time.monotonic() < deadline:
            time.sleep(0.01)
        with_client: list[float] = []
        received = {"TRANSFORM": 0, "IMAGE": 0}
        t_next = time.perf_counter()
        for k in range(cycles):
            t0 = time.perf_counter()
            bridge.publish((0.001 * np.sin(0.1 * k), 0.0), Frame(img, 0.0, cycles + k))
            with_client.append(time.perf_counter() - t0)
            for m in client.get_latest_messages():
                received[m.message_type] = received.get(m.message_type, 0) + 1
            t_next += period
            time.sleep(max(0.0, t_next - time.perf_counter()))
        client.stop()
        out["publish_with_client"] = _pct(with_client)
        out["received_latest_per_poll"] = received
        out["bridge_stats"] = dict(bridge.stats)
    finally:
        bridge.close()
    return out


def bench_loop(cfg: Any, seconds: float) -> dict[str, Any]:
    """Real-time control loop on the fake-serial backend tracking the paper's circle."""
    from server.backends import build_fake_serial_backend
    from server.clock import MonotonicClock
    from server.commands import SetTrajectory, SetValveCompensation, Start
    from server.loop import ControlService

    clock = MonotonicClock()
    backend = build_fake_serial_backend(cfg, clock)
    svc = ControlService(cfg, backend.actuators, backend.frames, clock=clock, beats=backend.beats,
                         truth=backend.truth)
    errors: list[float] = []
    actuate: list[float] = []
    total: list[float] = []
    modes: set[str] = set()

    def on(snap: Any) -> None:
        modes.add(snap.mode)
        ms = snap.loop_stats.stage_ms
        actuate.append(ms.get("actuate", float("nan")) * 1e-3)
        total.append(ms.get("total", float("nan")) * 1e-3)
        if snap.truth is not None and snap.mode == "tracking" and snap.cycle * cfg.loop.period > 2.0:
            errors.append(float(np.hypot(*(np.asarray(snap.truth["tip"][:2]) - np.asarray(snap.desired)))))

    svc.add_listener(on)
    for c in (SetValveCompensation(False), SetTrajectory("circle", radius=0.006, speed=0.002), Start(source="bench")):
        svc.submit(c)
    try:
        svc.start()
        time.sleep(seconds)
        snap = svc.snapshot()
    finally:
        svc.stop()
        backend.close()
    stats = snap.loop_stats
    return {"seconds": seconds, "cycles": snap.cycle, "modes": sorted(modes), "rate_hz": stats.rate,
            "jitter_p99_ms": stats.jitter_p99 * 1e3, "overruns": stats.overruns,
            "cycle": _pct([v for v in total if np.isfinite(v)]),
            "actuate": _pct([v for v in actuate if np.isfinite(v)]),
            "eps_true_mm": float(np.mean(errors) * 1e3) if errors else float("nan"), "faults": list(snap.faults)}


@guarded
def _main(args: argparse.Namespace) -> int:
    cfg = load_config(args.config)
    if args.baud is not None:
        cfg = replace(cfg, hardware={"baud": args.baud})
    load = os.getloadavg()
    res: dict[str, Any] = {"load_average": load, "drives": bench_drives(cfg, args.cycles)}
    d = res["drives"]
    print(f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} (2 shared cores: figures vary)")
    print(f"drives (ElmoActuators <-> 3 fake drives on ptys, {d['cycles']} cycles of servo_jp + measured_jp):")
    print(f"  cycle p50 {d['p50_ms']:.2f} ms  p99 {d['p99_ms']:.2f} ms  max {d['max_ms']:.2f} ms (pty: no wire time)")
    print(f"  per axis per cycle: {d['transactions_per_axis_cycle']:.1f} transactions, "
          f"{d['bytes_out_per_axis_cycle']:.1f} B out, {d['bytes_in_per_axis_cycle']:.1f} B in")
    print(f"  wire time per cycle: {d['wire_ms_per_cycle_at_baud']:.1f} ms at {d['baud']} baud, "
          f"{d['wire_ms_per_cycle_at_115200']:.1f} ms at 115200 (period {cfg.loop.period * 1e3:.0f} ms)")
    if not args.no_igtl:
        res["igtl"] = bench_igtl(cfg, args.igtl_cycles, cfg.loop.period)
        g = res["igtl"]
        print(f"OpenIGTLink ({args.igtl_cycles} publishes each, {cfg.ultrasound.width_px}x{cfg.ultrasound.height_px} frames):")
        for key in ("publish_no_client", "publish_with_client"):
            v = g[key]
            print(f"  {key}: p50 {v['p50_ms'] * 1e3:.1f} us  p99 {v['p99_ms'] * 1e3:.1f} us  max {v['max_ms'] * 1e3:.1f} us")
        s = g["bridge_stats"]
        print(f"  sent {s['sent_transforms']} TRANSFORM + {s['sent_images']} IMAGE, "
              f"discarded unsent {s['discarded_unsent']}, errors {s['errors']}")
    if args.loop > 0:
        res["loop"] = lp = bench_loop(cfg, args.loop)
        print(f"control loop on fake-serial, real time {lp['seconds']:g} s, circle 6 mm @ 2 mm/s, images:")
        print(f"  {lp['cycles']} cycles, modes {lp['modes']}, rate {lp['rate_hz']:.2f} Hz, jitter p99 "
              f"{lp['jitter_p99_ms']:.2f} ms, overruns {lp['overruns']}")
        print(f"  cycle p50 {lp['cycle']['p50_ms']:.2f} ms p99 {lp['cycle']['p99_ms']:.2f} ms; actuate (serial) "
              f"p50 {lp['actuate']['p50_ms']:.2f} ms p99 {lp['actuate']['p99_ms']:.2f} ms")
        print(f"  mean error vs true tip after 2 s: {lp['eps_true_mm']:.3f} mm; faults {lp['faults'] or 'none'}")
    if args.json:
        write_json(res, args.json)
    return 0


def register(bench_sub: argparse._SubParsersAction) -> None:
    """Add ``rads bench serial``."""
    p = bench_sub.add_parser(
        "serial", help="Elmo driver cycle cost on fake drives, wire time at the baud, OpenIGTLink publish cost",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--cycles", type=int, default=500, help="drive cycles (default 500)")
    p.add_argument("--baud", type=int, default=None, help="baud for the wire-time estimate (default: config)")
    p.add_argument("--igtl-cycles", type=int, default=100, help="publishes per OpenIGTLink case (default 100)")
    p.add_argument("--no-igtl", action="store_true", help="skip the OpenIGTLink part")
    p.add_argument("--loop", type=float, default=0.0, metavar="S",
                   help="also run the real-time loop on fake-serial for S seconds (default: skip)")
    p.add_argument("--json", metavar="OUT", default=None, help="also write the figures as JSON")
    add_config_argument(p)
    p.set_defaults(func=_main)
