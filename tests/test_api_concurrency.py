"""Many clients at once against a real server (issue 7): uvicorn on a free loopback port in
a thread (E's ``ConsoleProcess``), the control loop thread on the monotonic clock with the
simulator behind it. Bounded request counts, no timing assertions.

Checked: commands are serialised (every setting the loop ever applied is exactly one
accepted request, never a mix of two; nothing accepted is refused later at apply time);
the loop thread keeps running with no exception fault (its deadline statistics are printed,
not asserted); the true tip stays in the box and out of the regions; without the token
nothing changes, over REST or over the WebSocket; the token is never returned in a response
nor written to any log or to stdout/stderr.
"""

from __future__ import annotations

import json
import logging
import secrets
import threading
from typing import Any

import httpx
import numpy as np
import pytest
from websockets.sync.client import connect

from rads_core.config import RadsConfig, replace
from rads_core.regions import ConvexRegion
from server.clock import MonotonicClock
from server.faults import SAFETY_TOLERANCE
from server.service import ConsoleProcess, build_service

TOKEN = "conc-" + secrets.token_hex(12)
AUTH = {"Authorization": f"Bearer {TOKEN}"}
N_COMMANDERS = 3
N_REQUESTS = 25
N_STREAMERS = 3
N_MESSAGES = 25


class _Capture(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        try:
            self.lines.append(self.format(record))
        except Exception:  # noqa: BLE001
            self.lines.append(str(record.msg))


@pytest.fixture
def server() -> Any:
    cfg = replace(RadsConfig(), plant={"use_images": False, "dropout_rate": 0.0})
    service, backend = build_service(cfg, "sim", clock=MonotonicClock(), seed=3)
    seen: list[tuple[Any, ...]] = []
    events: list[str] = []

    def listener(snap: Any) -> None:
        lim = snap.limits
        tip = None if not snap.truth else tuple(float(v) for v in snap.truth["tip"][:2])
        seen.append((snap.cycle, snap.mode, tuple(snap.desired), (lim.position_max, lim.speed_max),
                     tip, dict(snap.regions), snap.valve_enabled))
        events.extend(e for e in snap.events if e not in events)

    service.add_listener(listener)
    proc = ConsoleProcess(service, cfg, token=TOKEN, host="127.0.0.1", api_port=0,
                          console=False, on_close=backend.close)
    handler = _Capture()
    root = logging.getLogger()
    old_level = root.level
    root.addHandler(handler)
    root.setLevel(logging.DEBUG)
    for name in ("uvicorn", "uvicorn.access", "uvicorn.error", "httpx", "httpcore", "websockets"):
        logging.getLogger(name).setLevel(logging.DEBUG)
    proc.start()
    try:
        yield proc, service, cfg, seen, events, handler
    finally:
        proc.stop()
        root.removeHandler(handler)
        root.setLevel(old_level)


def _commander(base: str, seed: int, out: dict[str, Any]) -> None:
    rng = np.random.default_rng(seed)
    with httpx.Client(base_url=base, headers=AUTH, timeout=10.0) as c:
        for _ in range(N_REQUESTS):
            r = rng.random()
            if r < 0.45:
                body = {"x_mm": round(float(rng.uniform(-12, 12)), 3),
                        "y_mm": round(float(rng.uniform(-12, 12)), 3)}
                resp = c.put("/api/desired", json=body)
                if resp.status_code == 200:
                    out["desired"].append((body["x_mm"] / 1e3, body["y_mm"] / 1e3))
            elif r < 0.6:
                body = {"position_max_mm": round(float(rng.uniform(5, 12)), 3),
                        "speed_max_mm_s": round(float(rng.uniform(5, 25)), 3)}
                resp = c.put("/api/limits", json=body)
                if resp.status_code == 200:
                    out["limits"].append((body["position_max_mm"] / 1e3, body["speed_max_mm_s"] / 1e3))
            elif r < 0.72:
                # a strip near the +x edge, where no desired point ever is (|x| <= 6 mm accepted
                # only when the box allows; the strip starts at 7 mm)
                y0 = float(rng.uniform(-9, 5))
                resp = c.post("/api/regions", json={"vertices_mm": [[7.0, y0], [9.5, y0], [9.5, y0 + 4], [7.0, y0 + 4]]})
            elif r < 0.8:
                state = c.get("/api/regions").json()
                rid = state[0]["id"] if state else "nope"
                resp = c.delete(f"/api/regions/{rid}")
            elif r < 0.9:
                resp = c.post(str(rng.choice(["/api/start", "/api/hold"])))
            else:
                resp = c.put("/api/ahv", json={"enabled": False})
            out["status"].append(resp.status_code)
            out["texts"].append(resp.text + json.dumps(dict(resp.headers)))


def _intruder(base: str, seed: int, out: dict[str, Any]) -> None:
    rng = np.random.default_rng(seed)
    bad_headers = [{}, {"Authorization": "Bearer not-the-token"}, {"Authorization": TOKEN},
                   {"Authorization": f"Bearer {TOKEN[:-1]}"}, {"X-Token": TOKEN}]
    with httpx.Client(base_url=base, timeout=10.0) as c:
        for i in range(N_REQUESTS):
            h = bad_headers[i % len(bad_headers)]
            kind = int(rng.integers(0, 5))
            if kind == 0:
                resp = c.put("/api/desired", json={"x_mm": 9.0, "y_mm": 9.0}, headers=h)
            elif kind == 1:
                resp = c.post("/api/estop", headers=h)
            elif kind == 2:
                resp = c.put("/api/limits", json={"position_max_mm": 10.0, "speed_max_mm_s": 20.0}, headers=h)
            elif kind == 3:
                resp = c.post("/api/regions", json={"vertices_mm": [[-1, -1], [1, -1], [1, 1]]}, headers=h)
            else:
                resp = c.post(f"/api/reset?token={TOKEN[:-2]}", headers=h)
            out["status"].append(resp.status_code)
            out["texts"].append(resp.text)


def _streamer(ws_url: str, send_commands: bool, out: dict[str, Any]) -> None:
    cycles: list[int] = []
    with connect(ws_url, open_timeout=10, close_timeout=2) as ws:
        for i in range(N_MESSAGES):
            text = ws.recv(timeout=10)
            assert isinstance(text, str)
            out["texts"].append(text)
            msg = json.loads(text)
            cycles.append(int(msg["cycle"]))
            if send_commands and i % 5 == 0:
                # the stream is read-only: commands over the socket must do nothing
                ws.send(json.dumps({"type": "estop"}))
                ws.send(json.dumps({"type": "set_desired", "x": 0.009, "y": 0.009, "token": TOKEN}))
                ws.send(json.dumps({"command": "reset", "token": "wrong"}))
    out["cycles"].append(cycles)


def _wait_mode(service: Any, mode: str, cycles: int = 100) -> bool:
    """Wait (bounded by loop cycles, not by time) until the loop publishes ``mode``."""
    import time

    start = service.snapshot().cycle
    guard = time.monotonic() + 60.0  # only against a dead loop; never the test's verdict
    while service.snapshot().cycle < start + cycles and service.running and time.monotonic() < guard:
        if service.snapshot().mode == mode:
            return True
        time.sleep(0.005)
    return service.snapshot().mode == mode


def test_many_clients_command_and_stream_at_once(server: Any, capfd: pytest.CaptureFixture[str]) -> None:
    proc, service, cfg, seen, events, logs = server
    base = proc.api_url
    ws_base = base.replace("http://", "ws://")
    with httpx.Client(base_url=base, headers=AUTH, timeout=10.0) as c:
        assert c.put("/api/ahv", json={"enabled": False}).status_code == 200
        assert c.post("/api/start").status_code == 200
    cmd_out = [{"desired": [], "limits": [], "status": [], "texts": []} for _ in range(N_COMMANDERS)]
    bad_out = {"status": [], "texts": []}
    stream_out: dict[str, Any] = {"texts": [], "cycles": []}
    threads = [threading.Thread(target=_commander, args=(base, 100 + i, cmd_out[i])) for i in range(N_COMMANDERS)]
    threads.append(threading.Thread(target=_intruder, args=(base, 7, bad_out)))
    threads += [threading.Thread(target=_streamer, args=(f"{ws_base}/api/stream", i == 0, stream_out))
                for i in range(N_STREAMERS)]
    threads.append(threading.Thread(target=_streamer, args=(
        f"{ws_base}/api/stream?token=not-it", True, stream_out)))
    errors: list[str] = []

    def guard(th: threading.Thread) -> None:
        try:
            th.run()
        except Exception as exc:  # noqa: BLE001
            errors.append(f"{th.name}: {type(exc).__name__}: {exc}")

    runners = [threading.Thread(target=guard, args=(th,)) for th in threads]
    for th in runners:
        th.start()
    for th in runners:
        th.join(120)
    assert not any(th.is_alive() for th in runners)
    assert errors == []

    # nobody could e-stop so far: the tokenless clients and the WebSocket messages tried
    n_before = len(seen)
    assert "estop" not in {m for _, m, *_ in seen[:n_before]}
    # E-stop by one client: another client's start is refused until a reset with the token
    with httpx.Client(base_url=base, headers=AUTH, timeout=10.0) as a, \
            httpx.Client(base_url=base, headers=AUTH, timeout=10.0) as b:
        assert a.post("/api/estop").status_code == 200
        assert _wait_mode(service, "estop") and not service.actuators.enabled
        assert b.post("/api/start").status_code == 409
        assert httpx.post(f"{base}/api/reset").status_code == 401
        assert b.get("/api/state").json()["mode"] == "estop"
        assert b.post("/api/reset").status_code == 200
        assert _wait_mode(service, "idle")
        assert b.post("/api/start").status_code == 200
        assert _wait_mode(service, "tracking")
    snap = service.snapshot()
    stats = snap.loop_stats
    with capfd.disabled():
        print(f"\nloop under load: {stats.cycles} cycles, rate {stats.rate:.1f} Hz, jitter p99 "
              f"{stats.jitter_p99 * 1e3:.2f} ms, overruns {stats.overruns}, cycle p99 "
              f"{stats.cycle_p99 * 1e3:.2f} ms")

    # --- the loop survived, no exception, no apply-time rejection
    assert service.running
    causes = [(t.target, t.cause) for t in service.supervisor.transitions]
    assert ("fault", "exception") not in causes and ("fault", "drive") not in causes, causes
    assert not [e for e in events if "rejected at apply" in e or "loop thread" in e], events

    # --- auth: every tokenless write refused, and nothing they asked for ever happened
    assert bad_out["status"] and set(bad_out["status"]) == {401}, bad_out["status"]
    assert (0.009, 0.009) not in {s[2] for s in seen}
    estops = [t for t in service.supervisor.transitions if t.target == "estop"]
    assert len(estops) == 1  # the one e-stop above, not the WebSocket or tokenless ones

    # --- serialisation: every applied setting is one accepted request, never a mixture
    accepted_d = {d for o in cmd_out for d in o["desired"]} | {(0.0, 0.0)}
    applied_d = {s[2] for s in seen}
    assert applied_d <= {tuple(np.round(d, 9)) for d in accepted_d} | accepted_d, applied_d - accepted_d
    hw = (cfg.limits.position_max, cfg.limits.speed_max)
    accepted_l = {(min(p, hw[0]), min(v, hw[1])) for o in cmd_out for p, v in o["limits"]} | {hw}
    applied_l = {s[3] for s in seen}
    assert all(any(np.allclose(a, b, rtol=0, atol=1e-12) for b in accepted_l) for a in applied_l), applied_l
    assert all(p <= hw[0] + 1e-12 and v <= hw[1] + 1e-12 for p, v in applied_l)
    assert sum(len(o["desired"]) for o in cmd_out) > 0 and max(o["status"].count(422) for o in cmd_out) > 0

    # --- safety of the true tip under all that
    for cycle, _mode, _desired, _limits, tip, regions, _valve in seen:
        if tip is None:
            continue
        assert max(abs(tip[0]), abs(tip[1])) <= hw[0] + SAFETY_TOLERANCE, (cycle, tip)
        for rid, verts in regions.items():
            assert ConvexRegion(np.asarray(verts)).intrusion_depth(np.asarray(tip)) <= SAFETY_TOLERANCE, (cycle, rid)

    # --- streams: every client got ordered, complete JSON states
    assert len(stream_out["cycles"]) == N_STREAMERS + 1
    for cycles in stream_out["cycles"]:
        assert len(cycles) == N_MESSAGES and cycles == sorted(cycles) and len(set(cycles)) == len(cycles)

    # --- the token: never in a response, never in a log line, never printed
    texts = [t for o in cmd_out for t in o["texts"]] + bad_out["texts"] + stream_out["texts"]
    assert texts and not any(TOKEN in t for t in texts)
    proc.stop()
    out, err = capfd.readouterr()
    assert TOKEN not in out and TOKEN not in err
    assert logs.lines is not None and not any(TOKEN in line for line in logs.lines)
