"""3D console (viser) and process wiring: geometry invariants, updates, region drafts, ports.

Browser rendering is covered by ``test_browser.py``; here the console runs headless (no
client) and its handlers are driven directly.
"""

from __future__ import annotations

import socket

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from console.app import Console3D, ConsolePortInUse
from console.geometry import Backbone, box_segments, polygon_problem, prism_mesh, ray_plane_z
from rads_core.config import RadsConfig, replace
from rads_core.kinematics import SheathGeometry, tip_position
from server.clock import SimClock
from server.service import ConsoleProcess, PortInUseError, build_service, resolve_token

GEOM = SheathGeometry()


@settings(max_examples=60, deadline=None)
@given(phi=st.floats(-np.pi, np.pi), kappa=st.floats(0.0, 80.0))
def test_backbone_follows_the_kinematics(phi, kappa):
    pts = Backbone(GEOM).points_mm(phi, kappa)
    # arc end = eq. (12) with no link; last point = the tip (arc + rigid link)
    arc_only = SheathGeometry(GEOM.arc_length, 0.0, GEOM.tendon_offset, GEOM.pulley_radius)
    np.testing.assert_allclose(pts[-2], np.asarray(tip_position(arc_only, phi, kappa)) * 1e3, atol=1e-9)
    np.testing.assert_allclose(pts[-1], np.asarray(tip_position(GEOM, phi, kappa)) * 1e3, atol=1e-9)
    np.testing.assert_allclose(pts[0], 0.0, atol=1e-12)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    # the arc is sampled evenly (chord <= arc step) and the link is l_t long
    assert np.all(seg[:-1] <= GEOM.arc_length * 1e3 / (len(pts) - 2) + 1e-9)
    assert seg[-1] == pytest.approx(GEOM.link_length * 1e3)


@settings(max_examples=40, deadline=None)
@given(x=st.floats(-12e-3, 12e-3), y=st.floats(-12e-3, 12e-3))
def test_backbone_arc_parameters_reach_the_tip(x, y):
    b = Backbone(GEOM)
    phi, kappa = b.arc_parameters(np.array([x, y]))
    tip = np.asarray(tip_position(GEOM, phi, kappa))
    r = np.hypot(x, y)
    if r < 0.999 * GEOM.reachable_radius:
        np.testing.assert_allclose(tip[:2], [x, y], atol=1e-9)
    else:  # clipped to the reachable disc, same direction
        assert np.hypot(*tip[:2]) == pytest.approx(0.999 * GEOM.reachable_radius, rel=1e-6)


@given(n=st.integers(3, 32), r=st.floats(0.5, 10.0), z=st.floats(0, 40), h=st.floats(0.1, 5))
def test_prism_mesh_is_closed_and_indexed(n, r, z, h):
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    verts, faces = prism_mesh(np.column_stack([r * np.cos(a), r * np.sin(a)]), z, h)
    assert verts.shape == (2 * n, 3) and faces.shape == (2 * (n - 2) + 2 * n, 3)
    assert faces.min() == 0 and faces.max() == 2 * n - 1
    # closed surface: every edge is shared by exactly two triangles
    edges: dict[tuple[int, int], int] = {}
    for f in faces:
        for i in range(3):
            e = tuple(sorted((int(f[i]), int(f[(i + 1) % 3]))))
            edges[e] = edges.get(e, 0) + 1
    assert set(edges.values()) == {2}
    # every vertex lies on one of the two caps z - h, z + h, and both caps are there (compared
    # with a tolerance: the mesh is float32, so rounding both sides to 4 digits could disagree)
    zs = np.asarray(verts[:, 2], dtype=float)
    bottom = np.isclose(zs, z - h, atol=1e-4)
    top = np.isclose(zs, z + h, atol=1e-4)
    assert np.all(bottom | top) and bottom.sum() == n and top.sum() == n


@given(ox=st.floats(-50, 50), oy=st.floats(-50, 50), oz=st.floats(30, 200),
       dx=st.floats(-1, 1), dy=st.floats(-1, 1), z=st.floats(0, 29))
def test_ray_plane_hits_the_plane(ox, oy, oz, dx, dy, z):
    d = np.array([dx, dy, -1.0])
    p = ray_plane_z((ox, oy, oz), tuple(d), z)
    assert p is not None
    t = (z - oz) / d[2]
    np.testing.assert_allclose(p, [ox + t * dx, oy + t * dy])
    assert ray_plane_z((ox, oy, oz), (dx, dy, 1.0), z) is None  # pointing away
    assert ray_plane_z((ox, oy, oz), (dx, dy, 0.0), z) is None  # parallel


def test_polygon_problem_matches_the_command_layer():
    assert polygon_problem(np.array([[0, 0], [4, 0]])) is None  # still drawing
    assert polygon_problem(np.array([[0, 0], [4, 0], [4, 4], [0, 4]])) is None
    assert "convex" in polygon_problem(np.array([[0, 0], [4, 0], [4, 4], [2, 1]]))
    assert polygon_problem(np.array([[0, 0], [4, 4], [4, 0], [0, 4]])) is not None
    segs = box_segments(10.0, 20.0, 30.0)
    assert segs.shape == (12, 2, 3)
    assert np.abs(segs[..., :2]).max() == 10.0


# ---------------------------------------------------------------------- console object


class FakeClient:
    """Stands in for a viser ClientHandle: records notifications and draft drawings."""

    def __init__(self, cid: int) -> None:
        self.client_id = cid
        self.notes: list[tuple[str, str]] = []

        class _Scene:
            def __getattr__(self, name):
                return lambda *a, **k: None

        self.scene = _Scene()

    def add_notification(self, title, body, **kw):
        self.notes.append((title, body))


@pytest.fixture
def console():
    cfg = replace(RadsConfig(), plant={"use_images": True})
    service, backend = build_service(cfg, clock=SimClock(), seed=4)
    service.run_steps(5)
    con = Console3D(service, cfg, port=0, token="console-token-1")
    con.start()
    con._stop.set()  # drive update() by hand
    con._thread.join(5)
    yield service, con
    con.stop()
    backend.close()


def test_console_updates_from_snapshots(console):
    service, con = console
    from server import commands as cmds

    service.submit(cmds.SetDesired(0.003, -0.002))
    service.submit(cmds.AddRegion(((0.004, -0.006), (0.008, -0.006), (0.008, 0.006), (0.004, 0.006))))
    service.run_steps(3)
    con.update()
    assert con.url.startswith("http://127.0.0.1:")
    assert con._desired_in.value == pytest.approx((3.0, -2.0))
    assert len(con._region_nodes) == 2  # prism + label
    assert con._region_pick.options == ("r1",)
    est = service.snapshot().estimate
    np.testing.assert_allclose(con._tip.position[:2], np.asarray(est[:2]) * 1e3, atol=1e-6)
    assert con._image.image.shape[2] == 4  # translucent texture of the live frame
    assert "IDLE" in con._status.content


def test_console_controls_need_the_token_and_go_through_the_command_layer(console):
    service, con = console
    from server import commands as cmds

    locked = FakeClient(1)
    assert con._submit(locked, cmds.EStop()) is False
    assert locked.notes and locked.notes[0][0] == "Locked"
    service.run_steps(1)
    assert service.snapshot().mode == "idle"
    assert con._submit(None, cmds.EStop()) is False  # programmatic widget sync never commands

    con._unlocked.add(2)
    ok = FakeClient(2)
    assert con._submit(ok, cmds.SetDesired(0.5, 0.0)) is False  # outside the box: refused
    assert ok.notes[-1][0] == "Rejected" and "x" in ok.notes[-1][1]
    assert con._submit(ok, cmds.EStop()) is True
    service.run_steps(1)
    assert service.snapshot().mode == "estop"


def test_region_drafts_refuse_non_convex_points(console):
    service, con = console
    con._unlocked.add(3)
    c = FakeClient(3)
    for p in [(0.0, 0.0), (4.0, 0.0), (4.0, 4.0)]:
        con._add_draft_point(c, p)
    con._add_draft_point(c, (2.0, 1.0))  # would make it non-convex
    assert c.notes[-1][0] == "Point refused"
    assert con._drafts[3] == [(0.0, 0.0), (4.0, 0.0), (4.0, 4.0)]
    con._add_draft_point(c, (0.0, 4.0))
    assert len(con._drafts[3]) == 4


def test_console_refuses_a_taken_port():
    cfg = RadsConfig()
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        con = Console3D(object(), cfg, port=port)
        with pytest.raises(ConsolePortInUse, match=str(port)):
            con.start()


# ---------------------------------------------------------------------- process wiring


def test_token_from_environment_or_generated():
    assert resolve_token({"RADS_TOKEN": "abcdefgh12"}) == ("abcdefgh12", False)
    tok, generated = resolve_token({})
    assert generated and len(tok) >= 32
    assert resolve_token({})[0] != tok
    with pytest.raises(ValueError, match="RADS_TOKEN"):
        resolve_token({"RADS_TOKEN": "short"})


def test_process_refuses_a_taken_api_port_and_cleans_up():
    cfg = RadsConfig()
    service, backend = build_service(cfg, clock=SimClock(), seed=0)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        proc = ConsoleProcess(service, cfg, token="tok-12345678", api_port=port, console_port=0,
                              realtime=False, on_close=backend.close)
        with pytest.raises(PortInUseError, match=f"api port {port}"):
            proc.start()
    assert not service.running


def test_process_stop_disables_the_motors_first():
    import httpx

    cfg = replace(RadsConfig(), plant={"use_images": False})
    service, backend = build_service(cfg, seed=0)
    proc = ConsoleProcess(service, cfg, token="tok-12345678", api_port=0, console_port=0,
                          console=False, realtime=False, on_close=backend.close)
    proc.start()
    try:
        r = httpx.post(f"{proc.api_url}/api/start", headers={"Authorization": "Bearer tok-12345678"})
        assert r.status_code == 200
        deadline = 100
        while service.snapshot().mode != "tracking" and deadline:
            import time

            time.sleep(0.05)
            deadline -= 1
        assert service.actuators.enabled
    finally:
        proc.stop()
    assert not service.running
    assert service.actuators.enabled is False
    modes = [t.target for t in service.snapshot().transitions]
    assert str(modes[-1]) == "estop"  # the e-stop went through the command layer first
