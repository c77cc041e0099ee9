"""``rads bench recording``: cost of session recording for the loop, throughput, crash loss.

Three measurements (frames are synthetic B-mode images from B's renderer at the
configured size, so the compression ratio is realistic):

1. **Loop impact.** A producer thread runs at ``--rate`` Hz on absolute deadlines for
   ``--seconds`` and calls ``record(fields, frame)`` every cycle (all schema fields set),
   once without and once with a recorder. It reports the ``record()`` call time (p50, p99,
   max) and the cycle wake-up lateness (p50/p99/max) in both runs: the writer thread shares
   the GIL, so this is the honest figure for "never blocks the loop".
2. **Throughput.** ``record()`` as fast as possible for ``--burst`` cycles with frames:
   records/s accepted, rows/s written by the writer, drops with the configured queue.
3. **Crash loss** (``--kill``): a subprocess records at ``--rate`` Hz with wall-clock
   times, is SIGKILLed after ``--seconds``; loss = kill time - last recorded time.

Timings on a shared machine vary: the load average is printed with the figures.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import textwrap
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rads_core.config import RadsConfig
from server.bench._report import summary, write_json
from server.cli._common import CliError, add_config_argument, guarded, load_config
from server.recording import CYCLE_FIELDS, Recording, SessionRecorder


def _frames(cfg: RadsConfig, n: int = 8) -> list[NDArray[np.uint8]]:
    from rads_core.ultrasound import UltrasoundRenderer

    r = UltrasoundRenderer(cfg.ultrasound, cfg.geometry.sheath_radius, seed=0, bank_size=2)
    rng = np.random.default_rng(0)
    return [r.render((0.003 * np.cos(k), 0.003 * np.sin(k)), rng=rng)[0] for k in range(n)]


def _fields(k: int, period: float) -> dict[str, Any]:
    row: dict[str, Any] = {}
    for spec in CYCLE_FIELDS:
        kind = np.dtype(spec.dtype).kind
        if kind == "f":
            row[spec.name] = 1e-3 * np.sin(0.1 * k + len(spec.name))
        elif kind == "S":
            row[spec.name] = "tracking" if spec.name == "mode" else ""
        else:
            row[spec.name] = k
    row["t"] = k * period
    return row


def _pct(x: list[float]) -> dict[str, float]:
    return summary(x, scale=1e6, suffix="_us", with_max=True)


def _paced(cfg: RadsConfig, frames: list[NDArray[np.uint8]], seconds: float, rate: float,
           path: Path | None) -> dict[str, Any]:
    rec = SessionRecorder(path, cfg) if path is not None else None
    period = 1.0 / rate
    n = int(seconds * rate)
    late: list[float] = []
    call: list[float] = []

    def run() -> None:
        t0 = time.monotonic() + 0.05
        for k in range(n):
            deadline = t0 + k * period
            while True:
                now = time.monotonic()
                if now >= deadline:
                    break
                time.sleep(min(deadline - now, 0.002))
            late.append(time.monotonic() - deadline)
            row = _fields(k, period)
            frame = frames[k % len(frames)]
            c0 = time.perf_counter()
            if rec is not None:
                rec.record(row, frame)
            call.append(time.perf_counter() - c0)

    th = threading.Thread(target=run, name="bench-loop")
    th.start()
    th.join()
    out: dict[str, Any] = {"cycles": n, "lateness": _pct(late)}
    if rec is not None:
        stats = rec.close()
        out["record_call"] = _pct(call)
        out["dropped"] = stats.dropped_records
        out["dropped_frames"] = stats.dropped_frames
        out["rows"] = stats.rows
        out["frames"] = stats.frames
        size = path.stat().st_size if path is not None else 0
        raw = stats.frames * frames[0].size
        out["file_bytes"] = size
        out["bytes_per_minute"] = size / max(seconds, 1e-9) * 60.0
        out["frame_compression_ratio"] = raw / max(size, 1)
    return out


def _burst(cfg: RadsConfig, frames: list[NDArray[np.uint8]], n: int, path: Path) -> dict[str, Any]:
    rec = SessionRecorder(path, cfg)
    t0 = time.perf_counter()
    accepted = sum(rec.record(_fields(k, 0.04), frames[k % len(frames)]) for k in range(n))
    t_put = time.perf_counter() - t0
    stats = rec.close()
    t_all = time.perf_counter() - t0
    return {"records": n, "accepted": int(accepted), "dropped": stats.dropped_records,
            "frames_written": stats.frames, "frames_shed": stats.dropped_frames,
            "accept_rate_per_s": n / t_put, "written_rows_per_s": stats.rows / t_all,
            "queue_size": cfg.recording.queue_size}


_CHILD = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from rads_core.config import RadsConfig
    from server.recording import SessionRecorder
    rate = float(sys.argv[2])
    img = np.random.default_rng(0).integers(0, 40, (480, 640), dtype=np.uint8)
    rec = SessionRecorder(sys.argv[1], RadsConfig())
    print("ready", flush=True)
    t0 = time.monotonic()
    k = 0
    while True:
        deadline = t0 + k / rate
        d = deadline - time.monotonic()
        if d > 0:
            time.sleep(d)
        rec.record({"t": time.time(), "cycle": k}, img)
        k += 1
    """
)


def _kill(seconds: float, rate: float, path: Path) -> dict[str, Any]:
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[2]))
    proc = subprocess.Popen([sys.executable, "-c", _CHILD, str(path), str(rate)],
                            stdout=subprocess.PIPE, text=True, env=env)
    try:
        assert proc.stdout is not None
        proc.stdout.readline()
        time.sleep(seconds)
        t_kill = time.time()
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait(10)
    with Recording(path) as r:
        t = r.field("t")
        n = r.n_cycles
        last = float(t[-1]) if n else float("nan")
        return {"rows_readable": n, "frames_readable": r.n_frames, "complete": r.complete,
                "loss_s": t_kill - last,
                "flush_interval_s": RadsConfig().recording.flush_interval}


@guarded
def _main(args: argparse.Namespace) -> int:
    cfg = load_config(args.config)
    if not args.seconds > 0 or not args.rate > 0 or args.burst < 1:
        raise CliError("--seconds and --rate must be > 0 and --burst >= 1")
    frames = _frames(cfg)
    out: dict[str, Any] = {"load_average": os.getloadavg(), "cpus": os.cpu_count(),
                           "frame_shape": list(frames[0].shape),
                           "frame_every": cfg.recording.frame_every}
    with tempfile.TemporaryDirectory(prefix="rads-bench-rec-") as d:
        out["baseline"] = _paced(cfg, frames, args.seconds, args.rate, None)
        out["recording"] = _paced(cfg, frames, args.seconds, args.rate, Path(d) / "paced.h5")
        out["burst"] = _burst(cfg, frames, args.burst, Path(d) / "burst.h5")
        if args.kill:
            out["kill"] = _kill(args.seconds, args.rate, Path(d) / "killed.h5")
    b, r = out["baseline"], out["recording"]
    print(f"load average {out['load_average'][0]:.2f} on {out['cpus']} CPUs; frames "
          f"{frames[0].shape[1]}x{frames[0].shape[0]} every {cfg.recording.frame_every}")
    print(f"paced {args.rate:g} Hz x {args.seconds:g} s:")
    rc = r["record_call"]
    print(f"  record() call        p50 {rc['p50_us']:.1f} us  p99 {rc['p99_us']:.1f} us  "
          f"max {rc['max_us']:.1f} us")
    for name, res in (("without recorder", b), ("with recorder", r)):
        la = res["lateness"]
        print(f"  wake-up lateness {name:<17} p50 {la['p50_us']:.0f} us  p99 {la['p99_us']:.0f} us"
              f"  max {la['max_us']:.0f} us")
    print(f"  dropped records {r['dropped']}, frames shed {r['dropped_frames']}, rows {r['rows']}, "
          f"frames {r['frames']}, file "
          f"{r['bytes_per_minute'] / 1e6:.1f} MB/min, frame compression x{r['frame_compression_ratio']:.2f}")
    bu = out["burst"]
    print(f"burst {bu['records']} records: accepted {bu['accepted']} ({bu['accept_rate_per_s']:.0f}/s), "
          f"dropped {bu['dropped']} (queue {bu['queue_size']}), written {bu['written_rows_per_s']:.0f} rows/s "
          f"with {bu['frames_written']} frames ({bu['frames_shed']} shed)")
    if "kill" in out:
        k = out["kill"]
        print(f"SIGKILL after {args.seconds:g} s: {k['rows_readable']} rows / {k['frames_readable']} "
              f"frames readable, lost the last "
              f"{k['loss_s']:.3f} s (flush interval {k['flush_interval_s']:g} s)")
    if args.json:
        write_json(out, args.json)
    return 0


def register(bench_sub: argparse._SubParsersAction) -> None:
    """Add ``rads bench recording``."""
    p = bench_sub.add_parser(
        "recording", help="recorder cost for the loop, throughput and crash loss",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--seconds", type=float, default=4.0, help="paced run length [s] (default 4)")
    p.add_argument("--rate", type=float, default=25.0, help="cycle rate [Hz] (default 25)")
    p.add_argument("--burst", type=int, default=2000, help="records in the burst test (default 2000)")
    p.add_argument("--kill", action="store_true", help="also measure the loss after SIGKILL")
    p.add_argument("--json", metavar="OUT", default=None, help="also write the figures as JSON")
    add_config_argument(p)
    p.set_defaults(func=_main)
