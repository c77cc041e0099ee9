"""REST + WebSocket API against the simulator (FastAPI test client, simulated clock).

The service runs on a :class:`server.clock.SimClock` and is stepped with ``run_steps``;
every command is applied at the next cycle boundary, so each test steps once after a
request before looking at the effect. "Nothing changed" is checked on the applied settings
and on the next snapshot.
"""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from rads_core.config import RadsConfig, replace
from server.api import create_app
from server.clock import SimClock
from server.service import build_service

TOKEN = "test-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
LOOPBACK = ("127.0.0.1", 50123)


def _cfg(images: bool = False) -> RadsConfig:
    return replace(RadsConfig(), plant={"use_images": images, "dropout_rate": 0.0})


@pytest.fixture
def rig():
    """(service, client) on a fresh simulated service; client on loopback."""
    service, backend = build_service(_cfg(), clock=SimClock(), seed=1)
    service.run_steps(2)
    app = create_app(service, token=TOKEN)
    with TestClient(app, client=LOOPBACK) as client:
        yield service, client
    backend.close()


def settled(service, n: int = 1):
    """Step the loop so queued commands are applied; return the new snapshot."""
    return service.run_steps(n)


def fingerprint(service) -> str:
    """Everything an operator command can change, as canonical JSON (after one cycle)."""
    snap = settled(service)
    return json.dumps({"settings": service.settings.to_dict(), "mode": str(snap.mode)},
                      sort_keys=True)


WRITES = [
    ("put", "/api/desired", {"x_mm": 1.0, "y_mm": 1.0}),
    ("put", "/api/ahv", {"enabled": False}),
    ("post", "/api/regions", {"vertices_mm": [[2, 2], [5, 2], [5, 5]]}),
    ("delete", "/api/regions/r1", None),
    ("put", "/api/limits", {"position_max_mm": 5.0, "speed_max_mm_s": 10.0}),
    ("post", "/api/trajectory", {"kind": "circle", "radius_mm": 3.0, "speed_mm_s": 2.0}),
    ("post", "/api/start", None),
    ("post", "/api/hold", None),
    ("post", "/api/estop", None),
    ("post", "/api/reset", None),
]


# ---------------------------------------------------------------------- reads


def test_health_and_state_are_open_on_loopback(rig):
    service, client = rig
    h = client.get("/api/health")
    assert h.status_code == 200
    assert h.json()["mode"] == "idle"
    s = client.get("/api/state")
    assert s.status_code == 200
    body = s.json()
    for key in ("mode", "measured_tip_mm", "estimated_tip_mm", "reference_mm", "desired_mm",
                "valve_compensation", "regions", "limits", "loop", "faults", "time_s"):
        assert key in body, key
    # millimetres: the straight sheath tip is at z = ell + l_t = 25 mm
    assert body["estimated_tip_mm"]["z_mm"] == pytest.approx(25.0, abs=1.0)
    assert body["limits"]["position_max_mm"] == pytest.approx(10.0)
    assert body["limits"]["speed_max_mm_s"] == pytest.approx(20.0)
    assert body["loop"]["rate_hz"] == pytest.approx(25.0)
    assert body["valve_compensation"] is True
    assert body["truth"]["tip_mm"][2] == pytest.approx(25.75, abs=1.0)


def test_reads_from_other_hosts_need_the_token(rig):
    service, _ = rig
    app = create_app(service, token=TOKEN)
    with TestClient(app, client=("10.1.2.3", 40000)) as remote:
        assert remote.get("/api/state").status_code == 401
        assert remote.get("/api/frame.jpg").status_code == 401
        assert remote.get("/api/state", headers=AUTH).status_code == 200
        assert remote.get("/api/health").status_code == 200  # liveness stays open


def test_openapi_documents_every_route(rig):
    _, client = rig
    spec = client.get("/openapi.json").json()
    for path in ("/api/health", "/api/state", "/api/desired", "/api/ahv", "/api/regions",
                 "/api/regions/{region_id}", "/api/limits", "/api/trajectory", "/api/start",
                 "/api/hold", "/api/estop", "/api/reset", "/api/frame.jpg"):
        assert path in spec["paths"], path
    assert "x_mm" in json.dumps(spec["components"]["schemas"]["DesiredRequest"])
    assert client.get("/docs").status_code == 200


def test_dashboard_is_served(rig):
    _, client = rig
    page = client.get("/")
    assert page.status_code == 200
    assert "E-STOP" in page.text
    assert "http" not in page.text.split("<body>")[0].replace("http-equiv", "")  # no CDN
    assert client.get("/static/app.js").status_code == 200
    assert client.get("/static/style.css").status_code == 200


def test_frame_jpg_is_the_annotated_frame():
    service, backend = build_service(_cfg(images=True), clock=SimClock(), seed=2)
    try:
        service.run_steps(12)
        with TestClient(create_app(service, token=TOKEN), client=LOOPBACK) as client:
            r = client.get("/api/frame.jpg")
        assert r.status_code == 200
        assert r.headers["content-type"] == "image/jpeg"
        img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
        cfg = service.cfg.ultrasound
        assert img.shape == (cfg.height_px, cfg.width_px, 3)
        # the detected circle is drawn in green around the detection
        det = service.snapshot().detection
        assert det is not None and det.found
        col, row = int(round(det.x_px + det.radius_px)), int(round(det.y_px))
        patch = img[row - 3:row + 4, col - 3:col + 4].reshape(-1, 3).astype(int)
        assert np.any((patch[:, 1] > 150) & (patch[:, 1] - patch[:, 2] > 60))
    finally:
        backend.close()


# ---------------------------------------------------------------------- auth


@pytest.mark.parametrize("method,path,body", WRITES)
@pytest.mark.parametrize("headers", [
    {}, {"Authorization": "Bearer wrong-token-000000000"}, {"Authorization": TOKEN},
    {"Authorization": f"Basic {TOKEN}"},
])
def test_writes_without_a_valid_token_are_401_and_change_nothing(rig, method, path, body, headers):
    service, client = rig
    if path == "/api/regions/r1":
        assert client.post("/api/regions", json={"vertices_mm": [[2, 2], [5, 2], [5, 5]]},
                           headers=AUTH).status_code == 201
    before = fingerprint(service)
    kwargs = {"headers": headers}
    if body is not None:
        kwargs["json"] = body
    r = client.request(method.upper(), path, **kwargs)
    assert r.status_code == 401
    assert r.headers.get("www-authenticate") == "Bearer"
    assert TOKEN not in r.text
    assert fingerprint(service) == before


def test_token_is_never_returned(rig):
    _, client = rig
    texts = [client.get(p).text for p in ("/api/state", "/api/health", "/openapi.json", "/api/info")]
    texts.append(client.put("/api/desired", json={"x_mm": 0, "y_mm": 0}, headers=AUTH).text)
    assert all(TOKEN not in t for t in texts)


# ---------------------------------------------------------------------- commands


def test_desired_and_ahv_take_effect(rig):
    service, client = rig
    r = client.put("/api/desired", json={"x_mm": 2.5, "y_mm": -1.0}, headers=AUTH)
    assert r.status_code == 200, r.text
    r = client.put("/api/ahv", json={"enabled": False}, headers=AUTH)
    assert r.status_code == 200
    settled(service)
    s = client.get("/api/state").json()
    assert s["desired_mm"] == pytest.approx({"x_mm": 2.5, "y_mm": -1.0})
    assert s["valve_compensation"] is False
    assert s["valve_target_mm"] is None
    # with compensation off, the reference is the desired offset itself
    assert s["reference_mm"] == pytest.approx({"x_mm": 2.5, "y_mm": -1.0})


def test_regions_lifecycle(rig):
    service, client = rig
    r = client.post("/api/regions", json={"vertices_mm": [[4, -6], [8, -6], [8, 6], [4, 6]]},
                    headers=AUTH)
    assert r.status_code == 201, r.text
    rid = r.json()["id"]
    settled(service)
    listed = client.get("/api/regions").json()
    assert [x["id"] for x in listed] == [rid]
    assert listed[0]["vertices_mm"][0] == pytest.approx([4.0, -6.0]) or len(listed[0]["vertices_mm"]) == 4
    assert client.get("/api/state").json()["regions"][0]["id"] == rid
    # a desired point inside the region is refused, naming the field
    bad = client.put("/api/desired", json={"x_mm": 6.0, "y_mm": 0.0}, headers=AUTH)
    assert bad.status_code == 422
    assert bad.json()["detail"][0]["loc"][-1] == "x_mm"
    assert rid in bad.json()["detail"][0]["msg"]
    assert client.delete(f"/api/regions/{rid}", headers=AUTH).status_code == 200
    settled(service)
    assert client.get("/api/regions").json() == []
    assert client.delete("/api/regions/nope", headers=AUTH).status_code == 404


def test_limits_and_trajectory(rig):
    service, client = rig
    r = client.put("/api/limits", json={"position_max_mm": 8.0, "speed_max_mm_s": 15.0}, headers=AUTH)
    assert r.status_code == 200, r.text
    settled(service)
    lim = client.get("/api/state").json()["limits"]
    assert lim["position_max_mm"] == pytest.approx(8.0)
    assert lim["speed_max_mm_s"] == pytest.approx(15.0)
    assert lim["hardware_position_max_mm"] == pytest.approx(10.0)
    r = client.post("/api/trajectory", json={"kind": "circle", "radius_mm": 6.0, "speed_mm_s": 2.0},
                    headers=AUTH)
    assert r.status_code == 200, r.text
    settled(service, 10)
    s = client.get("/api/state").json()
    assert s["trajectory"] == "circle"
    assert math.hypot(s["desired_mm"]["x_mm"], s["desired_mm"]["y_mm"]) == pytest.approx(6.0, abs=1e-6)
    r = client.post("/api/trajectory", json={"kind": "waypoints", "waypoints": [
        {"t_s": 0.0, "x_mm": 0.0, "y_mm": 0.0}, {"t_s": 2.0, "x_mm": 2.0, "y_mm": 1.0}]}, headers=AUTH)
    assert r.status_code == 200, r.text
    settled(service, 26)
    s = client.get("/api/state").json()
    assert s["trajectory"] == "waypoints"
    assert s["desired_mm"]["x_mm"] == pytest.approx(1.0, abs=0.1)
    assert client.post("/api/trajectory", json={"kind": "none"}, headers=AUTH).status_code == 200
    settled(service)
    assert client.get("/api/state").json()["trajectory"] is None


def test_mode_commands(rig):
    service, client = rig
    assert client.post("/api/start", headers=AUTH).status_code == 200
    snap = settled(service)
    assert snap.mode == "tracking", (snap.faults, snap.events, snap.transitions)
    assert client.post("/api/hold", headers=AUTH).status_code == 200
    assert settled(service).mode == "hold"
    assert client.post("/api/estop", headers=AUTH).status_code == 200
    snap = settled(service)
    assert snap.mode == "estop"
    assert service.actuators.enabled is False
    # start is refused in estop (409) and nothing changes
    before = fingerprint(service)
    r = client.post("/api/start", headers=AUTH)
    assert r.status_code == 409
    assert fingerprint(service) == before
    assert client.post("/api/reset", headers=AUTH).status_code == 200
    assert settled(service).mode == "idle"


# ---------------------------------------------------------------------- validation

INVALID = [
    ("put", "/api/desired", '{"x_mm": NaN, "y_mm": 0}', "x_mm"),
    ("put", "/api/desired", '{"x_mm": Infinity, "y_mm": 0}', "x_mm"),
    ("put", "/api/desired", '{"x_mm": "1.0", "y_mm": 0}', "x_mm"),
    ("put", "/api/desired", '{"x_mm": true, "y_mm": 0}', "x_mm"),
    ("put", "/api/desired", '{"x_mm": 1.0}', "y_mm"),
    ("put", "/api/desired", '{"x_mm": 1.0, "y_mm": 0, "z_mm": 3}', "z_mm"),
    ("put", "/api/desired", '{"x_mm": 50.0, "y_mm": 0}', "x_mm"),      # outside the tip box
    ("put", "/api/desired", '{"x_mm": 1e9, "y_mm": 0}', "x_mm"),
    ("put", "/api/desired", '[1, 2]', "body"),
    ("put", "/api/desired", 'not json', "body"),
    ("put", "/api/ahv", '{"enabled": "yes"}', "enabled"),
    ("put", "/api/ahv", '{"enabled": 1}', "enabled"),
    ("post", "/api/regions", '{"vertices_mm": [[0, 0], [1, 0]]}', "vertices_mm"),
    ("post", "/api/regions", '{"vertices_mm": [[0, 0], [4, 0], [4, 4], [2, 1]]}', "vertices_mm"),  # non-convex
    ("post", "/api/regions", '{"vertices_mm": [[0, 0], [4, 4], [4, 0], [0, 4]]}', "vertices_mm"),  # bow tie
    ("post", "/api/regions", '{"vertices_mm": [[0, 0], [1, 1], [2, 2]]}', "vertices_mm"),  # zero area
    ("post", "/api/regions", '{"vertices_mm": [[0, 0], [NaN, 1], [2, 0]]}', "vertices_mm"),
    ("post", "/api/regions", '{"vertices_mm": [[0, 0, 1], [1, 1, 1], [2, 0, 1]]}', "vertices_mm"),
    ("post", "/api/regions", json.dumps({"vertices_mm": [
        [5 * math.cos(a), 5 * math.sin(a)] for a in np.linspace(0, 2 * math.pi, 33, endpoint=False)]}),
     "vertices_mm"),
    ("put", "/api/limits", '{"position_max_mm": 20.0, "speed_max_mm_s": 10.0}', "position_max_mm"),
    ("put", "/api/limits", '{"position_max_mm": 5.0, "speed_max_mm_s": 50.0}', "speed_max_mm_s"),
    ("put", "/api/limits", '{"position_max_mm": -1.0, "speed_max_mm_s": 10.0}', "position_max_mm"),
    ("post", "/api/trajectory", '{"kind": "circle", "radius_mm": 6.0, "speed_mm_s": 30.0}', "speed_mm_s"),
    ("post", "/api/trajectory", '{"kind": "circle", "radius_mm": 12.0, "speed_mm_s": 2.0}', "radius_mm"),
    ("post", "/api/trajectory", '{"kind": "spiral"}', "body"),
    ("post", "/api/trajectory", '{"kind": "waypoints", "waypoints": [{"t_s": 1, "x_mm": 0, "y_mm": 0},'
     ' {"t_s": 1, "x_mm": 1, "y_mm": 0}]}', "waypoints"),
    ("post", "/api/trajectory", '{"kind": "waypoints", "waypoints": []}', "waypoints"),
]


@pytest.mark.parametrize("method,path,raw,field", INVALID)
def test_invalid_bodies_are_422_naming_the_field_and_change_nothing(rig, method, path, raw, field):
    service, client = rig
    before = fingerprint(service)
    r = client.request(method.upper(), path, content=raw,
                       headers={**AUTH, "Content-Type": "application/json"})
    assert r.status_code == 422, r.text
    locs = [d["loc"] for d in r.json()["detail"]]
    assert any(field in [str(x) for x in loc] for loc in locs), locs
    assert all(isinstance(d["msg"], str) and d["msg"] for d in r.json()["detail"])
    assert fingerprint(service) == before


def test_oversized_body_is_rejected_before_any_route(rig):
    service, client = rig
    before = fingerprint(service)
    huge = json.dumps({"vertices_mm": [[0.0, 0.0]] * 20000})
    r = client.post("/api/regions", content=huge, headers={**AUTH, "Content-Type": "application/json"})
    assert r.status_code == 413
    assert r.json()["detail"][0]["loc"] == ["body"]
    # chunked (no Content-Length) is counted too
    r = client.post("/api/regions", content=iter([huge.encode()[i:i + 4096] for i in range(0, len(huge), 4096)]),
                    headers={**AUTH, "Content-Type": "application/json"})
    assert r.status_code == 413
    assert fingerprint(service) == before


# ---------------------------------------------------------------------- stream


def test_stream_sends_the_newest_state(rig):
    service, client = rig
    with client.websocket_connect("/api/stream") as ws:
        first = ws.receive_json()
        assert first["mode"] == "idle"
        service.run_steps(3)
        second = ws.receive_json()
        assert second["cycle"] > first["cycle"]
        # skipped to the newest: 3 cycles ran, one message carries the last of them
        assert second["cycle"] == service.snapshot().cycle


def test_stream_rate_and_auth(rig):
    service, _ = rig
    app = create_app(service, token=TOKEN)
    with TestClient(app, client=("10.0.0.9", 40001)) as remote:
        from starlette.websockets import WebSocketDisconnect

        with pytest.raises(WebSocketDisconnect) as exc:
            with remote.websocket_connect("/api/stream") as ws:
                ws.receive_json()
        assert exc.value.code == 4401
        with remote.websocket_connect(f"/api/stream?rate_hz=5&token={TOKEN}") as ws:
            assert "estimated_tip_mm" in ws.receive_json()


def test_recordings_router_is_mounted(rig, tmp_path):
    service, _ = rig
    app = create_app(service, token=TOKEN, recordings_dir=tmp_path)
    with TestClient(app, client=LOOPBACK) as client:
        r = client.get("/api/recordings")
        assert r.status_code == 200, r.text
        assert r.json() == []
    with TestClient(app, client=("10.9.9.9", 1)) as remote:
        assert remote.get("/api/recordings").status_code == 401


# ---------------------------------------------------------------------- fuzzing


def _json_values():
    from hypothesis import strategies as st

    scalars = st.none() | st.booleans() | st.integers(-10**6, 10**6) | st.floats(allow_nan=False, allow_infinity=False) \
        | st.text(max_size=8)
    return st.recursive(scalars, lambda c: st.lists(c, max_size=5) | st.dictionaries(
        st.sampled_from(["x_mm", "y_mm", "enabled", "vertices_mm", "position_max_mm", "speed_max_mm_s",
                         "kind", "radius_mm", "speed_mm_s", "waypoints", "t_s", "extra"]), c, max_size=4),
        max_leaves=12)


@pytest.mark.parametrize("method,path", [
    ("PUT", "/api/desired"), ("PUT", "/api/ahv"), ("POST", "/api/regions"), ("PUT", "/api/limits"),
    ("POST", "/api/trajectory"),
])
def test_fuzzed_bodies_never_crash_and_rejections_change_nothing(method, path):
    from hypothesis import HealthCheck, given, settings

    service, backend = build_service(_cfg(), clock=SimClock(), seed=5)
    service.run_steps(2)
    try:
        with TestClient(create_app(service, token=TOKEN), client=LOOPBACK) as client:

            @settings(max_examples=60, deadline=None, suppress_health_check=list(HealthCheck))
            @given(body=_json_values())
            def check(body):
                before = fingerprint(service)
                r = client.request(method, path, json=body, headers=AUTH)
                assert r.status_code in (200, 201, 409, 422), (body, r.status_code, r.text)
                if r.status_code == 422:
                    assert r.json()["detail"], body
                    assert fingerprint(service) == before, body

            check()
    finally:
        backend.close()
