"""``rads bench console``: control-loop timing with browsers and a REST poller connected.

Runs the real-time console process (simulator backend, :class:`server.clock.MonotonicClock`,
uvicorn + viser in the same process) and measures the loop in two phases:

1. ``baseline``: nobody connected, for ``--baseline`` seconds;
2. ``loaded``: ``--browsers`` headless Chromium instances connected (each opens the pages
   given by ``--pages``: the 3D console and/or the dashboard) and a script polling
   ``GET /api/state`` at ``--poll-hz``, for ``--duration`` seconds.

Figures per phase: period jitter ``|t_k - t_{k-1} - T_s|`` (p50/p99/max), start lateness
against the deadline grid (the loop's own ``jitter_p99``), cycle compute time p99, deadline
misses (overruns) and the poller's achieved rate and latency. The target of the issue is
period jitter p99 < 5 ms with no deadline miss; the verdict is printed. The machine's other
load is part of the measurement: run it on a quiet machine.
"""

from __future__ import annotations

import argparse
import collections
import json
import time
from typing import Any

import numpy as np

from server.bench._report import summary
from server.cli._common import CliError, add_config_argument, guarded, load_config

__all__ = ["register", "run_bench"]

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--no-sandbox", "--headless=new", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
    "--disable-gpu", "--no-first-run", "--disable-background-networking",
    "--disable-component-update", "--disable-sync",
]


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``rads bench console``."""
    p = sub.add_parser(
        "console",
        help="loop jitter p99 with browsers and a 50 Hz REST poller connected",
        description=__doc__.split("\n\n")[1] if __doc__ else None,
    )
    add_config_argument(p)
    p.add_argument("--duration", type=float, default=20.0, help="loaded phase length [s] (default 20)")
    p.add_argument("--baseline", type=float, default=8.0, help="baseline phase length [s] (default 8; 0: skip)")
    p.add_argument("--browsers", type=int, default=2, help="headless Chromium instances (default 2)")
    p.add_argument("--pages", default="console,dashboard",
                   help="pages each browser opens: console, dashboard or both (default console,dashboard)")
    p.add_argument("--poll-hz", type=float, default=50.0, help="GET /api/state rate (default 50)")
    p.add_argument("--no-images", action="store_true",
                   help="simulate positions instead of rendering + segmenting frames")
    p.add_argument("--no-realtime", action="store_true",
                   help="leave the loop thread at normal priority and the GIL switch interval at 5 ms")
    p.add_argument("--json", action="store_true", help="print the figures as JSON")
    p.set_defaults(func=guarded(_main))


class _GcWatch:
    """Durations of the garbage collector's passes (any thread), by generation."""

    def __init__(self) -> None:
        self.t0 = 0.0
        self.pauses: list[tuple[int, float]] = []

    def __call__(self, phase: str, info: dict[str, int]) -> None:
        if phase == "start":
            self.t0 = time.perf_counter()
        else:
            self.pauses.append((int(info.get("generation", 0)), time.perf_counter() - self.t0))

    def summary(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for g in (0, 1, 2):
            d = [p for gen, p in self.pauses if gen == g]
            if d:
                out[f"gen{g}"] = {"count": len(d), "max_ms": max(d) * 1e3}
        return out


class _Recorder:
    """Loop listener: cycle start times and compute times (runs in the loop thread; tiny)."""

    def __init__(self) -> None:
        self.t: collections.deque[float] = collections.deque(maxlen=200_000)
        self.total_ms: collections.deque[float] = collections.deque(maxlen=200_000)
        self.overruns: collections.deque[int] = collections.deque(maxlen=200_000)
        self.cycles: collections.deque[int] = collections.deque(maxlen=200_000)
        self.slowest: tuple[float, dict[str, float]] = (0.0, {})

    def __call__(self, snap: Any) -> None:
        self.t.append(snap.t)
        self.cycles.append(snap.cycle)
        st = snap.loop_stats
        total = float(st.stage_ms.get("total", 0.0))
        self.total_ms.append(total)
        if total > self.slowest[0]:
            self.slowest = (total, dict(st.stage_ms))
        self.overruns.append(int(st.overruns))

    def mark(self) -> int:
        return len(self.t)


def _phase(rec: _Recorder, a: int, b: int, period: float, lateness_p99: float) -> dict[str, Any]:
    t = np.asarray(list(rec.t)[a:b])
    total = np.asarray(list(rec.total_ms)[a:b])
    ov = list(rec.overruns)[a:b]
    if t.size < 3:
        return {"cycles": int(t.size)}
    dev = np.abs(np.diff(t) - period) * 1e3
    worst = int(np.argmax(dev))
    return {
        "worst_gap": {"at_s": float(t[worst] - t[0]), "ms": float(np.diff(t)[worst] * 1e3),
                      "cycle_ms_before": float(total[worst]), "cycle_ms_after": float(total[worst + 1])},
        "cycles": int(t.size),
        "seconds": float(t[-1] - t[0]),
        "rate_hz": float((t.size - 1) / (t[-1] - t[0])),
        "period_jitter_ms": summary(dev, with_max=True),
        "start_lateness_p99_ms": lateness_p99 * 1e3,
        "cycle_compute_ms": summary(total, with_max=True),
        "deadline_misses": int(ov[-1] - ov[0]),
    }


_POLLER = r"""
import json, sys, time
import httpx
url, hz, duration = sys.argv[1], float(sys.argv[2]), float(sys.argv[3])
lat, n, err = [], 0, 0
period = 1.0 / hz
t0 = t_next = time.monotonic()
with httpx.Client(timeout=2.0) as client:
    while time.monotonic() - t0 < duration:
        s = time.perf_counter()
        try:
            r = client.get(url)
            r.raise_for_status()
            r.json()
            n += 1
            lat.append(time.perf_counter() - s)
        except Exception:
            err += 1
        t_next += period
        d = t_next - time.monotonic()
        if d > 0:
            time.sleep(d)
        else:
            t_next = time.monotonic()
dt = time.monotonic() - t0
lat.sort()
q = lambda p: lat[min(len(lat) - 1, int(p * len(lat)))] * 1e3 if lat else None
print(json.dumps({"requests": n, "errors": err, "rate_hz": n / dt, "latency_ms_p50": q(0.5),
                  "latency_ms_p99": q(0.99)}))
"""


def _thread_cpu() -> dict[str, float]:
    """CPU seconds per thread of this process (Python thread names), from /proc."""
    import os
    import threading

    names = {t.native_id: t.name for t in threading.enumerate()}
    tick = os.sysconf("SC_CLK_TCK")
    out: dict[str, float] = {}
    try:
        tids = os.listdir("/proc/self/task")
    except OSError:
        return out
    for tid in tids:
        try:
            with open(f"/proc/self/task/{tid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        cpu = (int(fields[11]) + int(fields[12])) / tick
        name = names.get(int(tid), "other")
        name = "viser/asyncio/pool" if name.startswith(("Thread-", "ThreadPool", "asyncio", "AnyIO")) else name
        out[name] = out.get(name, 0.0) + cpu
    return out


_BROWSERS = r"""
import sys, time
from playwright.sync_api import sync_playwright
exe, args, n, urls, duration = sys.argv[1], sys.argv[2].split(), int(sys.argv[3]), sys.argv[4].split(), float(sys.argv[5])
with sync_playwright() as pw:
    browsers = [pw.chromium.launch(executable_path=exe, args=args) for _ in range(n)]
    for b in browsers:
        for u in urls:
            b.new_page(viewport={"width": 1280, "height": 800}).goto(u)
    print("ready", flush=True)
    time.sleep(duration)
    for b in browsers:
        b.close()
"""


def _start_browsers(n: int, urls: list[str], duration: float) -> Any:
    """Headless Chromium instances driven from their own process (not sharing our GIL/heap)."""
    import subprocess
    import sys

    proc = subprocess.Popen(
        [sys.executable, "-c", _BROWSERS, CHROMIUM, " ".join(CHROMIUM_ARGS), str(n), " ".join(urls),
         str(duration)], stdout=subprocess.PIPE, text=True)
    line = proc.stdout.readline() if proc.stdout else ""
    if "ready" not in line:
        proc.kill()
        raise CliError("the browser process did not start (is playwright installed?)")
    return proc


def _start_poller(url: str, hz: float, duration: float) -> Any:
    """The REST poller as its own process (a lab script), so it does not share our GIL."""
    import subprocess
    import sys

    return subprocess.Popen([sys.executable, "-c", _POLLER, url, str(hz), str(duration)],
                            stdout=subprocess.PIPE, text=True)


def run_bench(cfg: Any, *, duration: float, baseline: float, browsers: int, pages: list[str],
              poll_hz: float, realtime: bool = True) -> dict[str, Any]:
    """Run both phases and return the figures (see the module docstring)."""
    from pathlib import Path

    from server.service import ConsoleProcess, build_service

    if browsers > 0 and not Path(CHROMIUM).exists():
        raise CliError(f"Chromium not found at {CHROMIUM} (apt-get install chromium)")
    token = "bench-token-" + str(int(time.time()))
    service, backend = build_service(cfg, "sim", seed=0)
    rec = _Recorder()
    service.add_listener(rec)
    proc = ConsoleProcess(service, cfg, token=token, api_port=0, console_port=0,
                          on_close=backend.close, realtime=realtime)
    proc.start()
    period = float(cfg.loop.period)
    result: dict[str, Any] = {"period_ms": period * 1e3, "browsers": browsers, "pages": pages,
                              "poll_hz": poll_hz, "images": cfg.plant.use_images,
                              "scheduling": proc.priority_note}
    try:
        headers = {"Authorization": f"Bearer {token}"}
        import httpx

        httpx.post(f"{proc.api_url}/api/start", headers=headers, timeout=5)
        time.sleep(2.0)  # settle (first MPC solves, caches)
        if baseline > 0:
            a = rec.mark()
            time.sleep(baseline)
            result["baseline"] = _phase(rec, a, rec.mark(), period,
                                        service.snapshot().loop_stats.jitter_p99)
        urls = [str(proc.console_url) if name == "console" else f"{proc.api_url}/" for name in pages]
        browsers_proc = _start_browsers(browsers, urls, duration + 6.0) if browsers > 0 else None
        try:
            time.sleep(3.0)  # pages load and connect
            poller = _start_poller(f"{proc.api_url}/api/state", poll_hz, duration + 1.0)
            time.sleep(1.0)  # the poller process starts up
            import gc

            watch = _GcWatch()
            gc.callbacks.append(watch)
            rec.slowest = (0.0, {})
            a = rec.mark()
            cpu0 = _thread_cpu()
            time.sleep(duration)
            cpu1 = _thread_cpu()
            b_mark = rec.mark()
            gc.callbacks.remove(watch)
            result["slowest_cycle_stages_ms"] = {k: round(v, 2) for k, v in rec.slowest[1].items()}
            result["gc"] = watch.summary()
            result["thread_cpu_percent"] = {
                k: round(100.0 * (v - cpu0.get(k, 0.0)) / duration, 1) for k, v in sorted(cpu1.items())
                if v - cpu0.get(k, 0.0) > 0.005 * duration}
            out, _ = poller.communicate(timeout=30)
            try:
                poll: dict[str, Any] = json.loads(out.strip().splitlines()[-1])
            except (ValueError, IndexError):
                poll = {"error": "poller produced no result"}
            result["loaded"] = _phase(rec, a, b_mark, period, service.snapshot().loop_stats.jitter_p99)
            result["poller"] = poll
            result["console_update_ms_mean"] = (
                proc.console.update_seconds / max(proc.console.updates, 1) * 1e3 if proc.console else None)
        finally:
            if browsers_proc is not None:
                browsers_proc.kill()
                browsers_proc.communicate()
        result["final_mode"] = str(service.snapshot().mode)
    finally:
        proc.stop()
    loaded = result.get("loaded", {})
    p99 = loaded.get("period_jitter_ms", {}).get("p99")
    result["target"] = "period jitter p99 < 5 ms and no deadline miss"
    result["pass"] = bool(p99 is not None and p99 < 5.0 and loaded.get("deadline_misses", 1) == 0)
    return result


def _fmt_phase(name: str, ph: dict[str, Any]) -> str:
    if "period_jitter_ms" not in ph:
        return f"{name}: too few cycles ({ph.get('cycles')})"
    j = ph["period_jitter_ms"]
    c = ph["cycle_compute_ms"]
    return (f"{name:9s} {ph['cycles']:5d} cycles  {ph['rate_hz']:6.2f} Hz  period jitter p50 {j['p50']:6.2f}"
            f"  p99 {j['p99']:7.2f}  max {j['max']:7.2f} ms  start lateness p99 {ph['start_lateness_p99_ms']:7.2f} ms"
            f"  cycle p50 {c['p50']:6.2f} p99 {c['p99']:6.2f} max {c['max']:6.1f} ms"
            f"  deadline misses {ph['deadline_misses']}\n"
            f"{'':10s}worst period {ph['worst_gap']['ms']:.1f} ms at +{ph['worst_gap']['at_s']:.1f} s"
            f" (cycle before {ph['worst_gap']['cycle_ms_before']:.1f} ms)")


def _main(args: argparse.Namespace) -> int:
    from rads_core.config import replace

    cfg = load_config(args.config)
    if args.no_images:
        cfg = replace(cfg, plant={"use_images": False})
    pages = [p.strip() for p in args.pages.split(",") if p.strip()]
    for p in pages:
        if p not in ("console", "dashboard"):
            raise CliError(f"--pages: {p!r} is not console or dashboard")
    if not (args.duration > 0 and args.baseline >= 0 and args.browsers >= 0 and args.poll_hz > 0):
        raise CliError("--duration, --poll-hz must be > 0; --baseline, --browsers >= 0")
    res = run_bench(cfg, duration=args.duration, baseline=args.baseline, browsers=args.browsers,
                    pages=pages, poll_hz=args.poll_hz, realtime=not args.no_realtime)
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        print(f"rads bench console: T_s = {res['period_ms']:.0f} ms, images={res['images']}, "
              f"{res['browsers']} browser(s) x {','.join(res['pages'])}, poller {res['poll_hz']:.0f} Hz")
        print(f"scheduling: {res['scheduling']}")
        if "baseline" in res:
            print(_fmt_phase("baseline", res["baseline"]))
        print(_fmt_phase("loaded", res["loaded"]))
        pol = res["poller"]
        print(f"poller    {pol.get('requests')} requests, {pol.get('errors')} errors, "
              f"{pol.get('rate_hz', 0):.1f} Hz, latency p50 {pol.get('latency_ms_p50') or 0:.1f} "
              f"p99 {pol.get('latency_ms_p99') or 0:.1f} ms")
        if res.get("console_update_ms_mean") is not None:
            print(f"3D console update: {res['console_update_ms_mean']:.2f} ms mean per tick")
        if res.get("thread_cpu_percent"):
            print("CPU per thread (loaded, % of one core): " + ", ".join(
                f"{k} {v:.0f}" for k, v in res["thread_cpu_percent"].items()))
        if res.get("slowest_cycle_stages_ms"):
            print("slowest loaded cycle by stage [ms]: " + ", ".join(
                f"{k} {v:.1f}" for k, v in res["slowest_cycle_stages_ms"].items() if v >= 0.05))
        if res.get("gc"):
            print("garbage collector (loaded): " + ", ".join(
                f"{k} {v['count']}x max {v['max_ms']:.1f} ms" for k, v in res["gc"].items()))
        print(f"final mode: {res['final_mode']}")
        print(f"target ({res['target']}): {'PASS' if res['pass'] else 'FAIL'}")
    return 0 if res["pass"] else 1
