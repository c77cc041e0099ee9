"""Recordings REST routes on a small FastAPI app: list, download, report, 404, traversal."""

from __future__ import annotations

import io
import threading
import zipfile
from pathlib import Path

import h5py
import numpy as np
import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

from server.api.recordings_routes import make_router
from server.recording import Recording, SessionRecorder


def _write(path: Path, n: int) -> None:
    with SessionRecorder(path, queue_size=n + 10, blocking=True) as rec:
        for k in range(n):
            t = 0.04 * k
            rec.record({"t": t, "cycle": k, "mode": "tracking", "reference_x": 0.0,
                        "reference_y": 0.0, "true_x": 0.001, "true_y": 0.0,
                        "time_total_ms": 3.0}, np.zeros((8, 8), np.uint8))


@pytest.fixture
def client(tmp_path: Path) -> TestClient:
    rec_dir = tmp_path / "recordings"
    _write(rec_dir / "rads-a.h5", 100)
    _write(rec_dir / "rads-b.h5", 20)
    with h5py.File(rec_dir / "not-a-recording.h5", "w") as f:
        f["x"] = [1]
    (tmp_path / "secret.h5").write_bytes(b"outside")
    app = FastAPI()
    app.include_router(make_router(rec_dir))
    return TestClient(app)


def test_list(client: TestClient) -> None:
    r = client.get("/api/recordings")
    assert r.status_code == 200
    items = {i["id"]: i for i in r.json()}
    assert set(items) == {"rads-a", "rads-b"}
    a = items["rads-a"]
    assert a["cycles"] == 100 and a["frames"] == 100 and a["complete"] is True
    assert a["duration_s"] == pytest.approx(99 * 0.04)
    assert a["size_bytes"] > 0 and a["start_time_utc"].endswith("+00:00")


def test_list_of_missing_directory_is_empty(tmp_path: Path) -> None:
    app = FastAPI()
    app.include_router(make_router(tmp_path / "nope"))
    assert TestClient(app).get("/api/recordings").json() == []


def test_download(client: TestClient, tmp_path: Path) -> None:
    r = client.get("/api/recordings/rads-b")
    assert r.status_code == 200
    assert r.headers["content-type"] == "application/x-hdf5"
    assert "rads-b.h5" in r.headers["content-disposition"]
    assert r.content == (tmp_path / "recordings" / "rads-b.h5").read_bytes()
    with h5py.File(io.BytesIO(r.content), "r") as f:
        assert f["cycles/t"].shape == (20,)


@pytest.mark.parametrize("rec_id", ["nope", "not-a-recording"])
def test_unknown_is_404(client: TestClient, rec_id: str) -> None:
    assert client.get(f"/api/recordings/{rec_id}").status_code == 404
    assert client.get(f"/api/recordings/{rec_id}/report").status_code in (404, 422)


@pytest.mark.parametrize(
    "rec_id", ["..", "...", ".hidden", "..%2Fsecret", "%2E%2E", "a%5Cb", "%00", "a" * 200, "a b"]
)
def test_traversal_and_bad_ids_rejected(client: TestClient, rec_id: str) -> None:
    for url in (f"/api/recordings/{rec_id}", f"/api/recordings/{rec_id}/report"):
        r = client.get(url)
        assert r.status_code in (400, 404), (url, r.status_code)
        assert r.content != b"outside"


def test_report_html_zip_and_files(client: TestClient, tmp_path: Path) -> None:
    r = client.get("/api/recordings/rads-a/report")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert "Tracking error (Table 2)" in r.text
    assert r.text.count("data:image/png;base64,") == 5
    cached = tmp_path / "recordings" / ".reports" / "rads-a" / "report.html"
    mtime = cached.stat().st_mtime_ns
    assert client.get("/api/recordings/rads-a/report").text == r.text
    assert cached.stat().st_mtime_ns == mtime  # served from the cache
    z = client.get("/api/recordings/rads-a/report?format=zip")
    assert z.status_code == 200 and z.headers["content-type"] == "application/zip"
    names = set(zipfile.ZipFile(io.BytesIO(z.content)).namelist())
    assert {"rads-a/report.html", "rads-a/metrics.json", "rads-a/trajectory.png"} <= names
    png = client.get("/api/recordings/rads-a/report/trajectory.png")
    assert png.status_code == 200 and png.content[:8] == b"\x89PNG\r\n\x1a\n"
    m = client.get("/api/recordings/rads-a/report/metrics.json").json()
    assert m["errors"]["true"]["eps_x_mm"] == pytest.approx(1.0)
    assert client.get("/api/recordings/rads-a/report/..%2F..%2Fsecret.h5").status_code == 404
    assert client.get("/api/recordings/rads-a/report?format=pdf").status_code == 422


def test_a_recording_in_progress_is_listed_and_downloadable(tmp_path: Path) -> None:
    rec_dir = tmp_path / "live"
    rec = SessionRecorder(rec_dir / "live.h5", flush_interval=0.05, queue_size=100)
    try:
        for k in range(20):
            rec.record({"t": 0.04 * k, "cycle": k})
        for _ in range(400):  # wait for the first flush (bounded; no timing assertion)
            if rec.stats.rows == 20:
                break
            threading.Event().wait(0.01)
        assert rec.stats.rows == 20
        app = FastAPI()
        app.include_router(make_router(rec_dir))
        client = TestClient(app)
        items = client.get("/api/recordings").json()
        assert [(i["id"], i["cycles"], i["complete"]) for i in items] == [("live", 20, False)]
        r = client.get("/api/recordings/live")
        assert r.status_code == 200 and len(r.content) > 0
        with Recording(rec_dir / "live.h5") as live:
            assert live.n_cycles == 20
            rec.record({"t": 0.8, "cycle": 20})
            for _ in range(400):
                if rec.stats.rows == 21:
                    break
                threading.Event().wait(0.01)
            live.refresh()
            assert live.n_cycles == 21 and live.field("cycle")[-1] == 20
    finally:
        rec.close()
    items = TestClient(app).get("/api/recordings").json()
    assert [(i["cycles"], i["complete"]) for i in items] == [(21, True)]
