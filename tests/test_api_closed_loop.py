"""Closed loop through the REST API: the simulated tip converges; forbidden regions hold.

The service runs on the simulated clock (deterministic for the seed, as fast as the
machine allows); every command goes through the HTTP routes; the truth (the simulated tip,
not the measurement) comes from ``GET /api/state``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from fastapi.testclient import TestClient

from rads_core.config import RadsConfig, replace
from rads_core.regions import ConvexRegion
from server.api import create_app
from server.clock import SimClock
from server.service import build_service

TOKEN = "closed-loop-token-42"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


# The estimate differs from the true tip (model mismatch, noise, delay), so the regions
# are kept with a clearance: the MPC plans 0.5 mm away from them and the last-line clamp
# inflates them by 0.3 mm. (With both margins at their default 0 the true tip can touch
# about 0.1 mm into a region.)
MARGINS = {"mpc": {"region_margin": 0.5e-3}, "loop": {"region_margin": 0.3e-3}}


@pytest.fixture(params=[False, True], ids=["positions", "images"])
def rig(request):
    cfg = replace(RadsConfig(), plant={"use_images": request.param}, **MARGINS)
    service, backend = build_service(cfg, clock=SimClock(), seed=7)
    service.run_steps(2)
    with TestClient(create_app(service, token=TOKEN), client=("127.0.0.1", 50000)) as client:
        yield service, client
    backend.close()


def true_tip(client) -> np.ndarray:
    s = client.get("/api/state").json()
    return np.asarray(s["truth"]["tip_mm"][:2])


def test_tip_converges_to_the_desired_point(rig):
    service, client = rig
    assert client.put("/api/ahv", json={"enabled": False}, headers=AUTH).status_code == 200
    target = np.array([4.0, -3.0])
    assert client.put("/api/desired", json={"x_mm": 4.0, "y_mm": -3.0}, headers=AUTH).status_code == 200
    assert client.post("/api/start", headers=AUTH).status_code == 200
    errors = []
    for _ in range(100):  # 4 s of simulated time
        service.run_steps(1)
        errors.append(float(np.linalg.norm(true_tip(client) - target)))
    state = client.get("/api/state").json()
    assert state["mode"] == "tracking", state["faults"]
    assert errors[0] > 3.0  # it started far away
    assert max(errors[-25:]) < 0.6, errors[-25:]  # and stays within 0.6 mm over the last second


def test_tip_never_enters_a_region_drawn_across_its_path(rig):
    service, client = rig
    assert client.put("/api/ahv", json={"enabled": False}, headers=AUTH).status_code == 200
    wall = [[2.0, -3.0], [3.0, -3.0], [3.0, 3.0], [2.0, 3.0]]
    r = client.post("/api/regions", json={"vertices_mm": wall}, headers=AUTH)
    assert r.status_code == 201, r.text
    region = ConvexRegion(np.asarray(wall) / 1e3)
    assert client.put("/api/desired", json={"x_mm": 5.0, "y_mm": 0.0}, headers=AUTH).status_code == 200
    assert client.post("/api/start", headers=AUTH).status_code == 200
    closest = math.inf
    progress = 0.0
    for _ in range(150):  # 6 s
        service.run_steps(1)
        tip = true_tip(client)
        depth = float(region.signed_distance(tip / 1e3))  # < 0 inside
        closest = min(closest, depth)
        progress = max(progress, float(tip[0]))
        assert not bool(region.contains(tip / 1e3)), f"true tip {tip} mm entered the region"
    assert client.get("/api/state").json()["mode"] == "tracking"
    # it pushed up against the wall (came within 1 mm of it) without crossing
    assert progress > 1.0, progress
    assert closest > 0.0
