"""``rads serve`` as a user runs it: a subprocess, URLs and token printed, Ctrl-C stops it."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time

import httpx

TOKEN = "serve-test-token-99"


def _serve(*args: str) -> subprocess.Popen:
    env = {**os.environ, "RADS_TOKEN": TOKEN, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen(
        [sys.executable, "-c", "import sys; from server.cli import main; sys.exit(main(sys.argv[1:]))",
         "serve", *args],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
    )


def _banner(proc: subprocess.Popen, timeout: float = 90.0) -> str:
    """stdout of ``rads serve`` up to its "Press Ctrl-C" line (or EOF / ``timeout`` s)."""
    lines: list[str] = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line)
        if "Press Ctrl-C" in line:
            break
    return "".join(lines)


def test_serve_prints_urls_and_token_and_stops_on_ctrl_c():
    proc = _serve("--api-port", "0", "--console-port", "0", "--no-realtime")
    try:
        text = _banner(proc)
        assert "access token (from RADS_TOKEN): " + TOKEN in text, text
        api = re.search(r"dashboard : (http://\S+)/", text).group(1)
        console = re.search(r"3D console: (http://\S+)", text).group(1)
        assert httpx.get(f"{api}/api/health", timeout=5).json()["loop_running"] is True
        assert httpx.get(console, timeout=5).status_code == 200
        r = httpx.post(f"{api}/api/start", headers={"Authorization": f"Bearer {TOKEN}"}, timeout=5)
        assert r.status_code == 200
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    assert "motors disabled first" in err and "stopped" in err


def test_serve_refuses_a_taken_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        proc = _serve("--api-port", str(port), "--console-port", "0", "--no-realtime")
        out, err = proc.communicate(timeout=90)
    assert proc.returncode == 2
    assert f"api port {port}" in err and "not available" in err


def test_serve_rejects_an_unknown_backend():
    proc = _serve("--backend", "warp-drive")
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 2
    assert "warp-drive" in err and "sim" in err


def test_serve_publishes_openigtlink_when_enabled(tmp_path):
    """``[igtl] enabled`` makes ``rads serve`` publish the tip TRANSFORM and the IMAGE."""
    import pyigtl

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        igtl_port = s.getsockname()[1]
    cfg = tmp_path / "igtl.toml"
    cfg.write_text(f"[igtl]\nenabled = true\nport = {igtl_port}\n")
    proc = _serve("--api-port", "0", "--no-console", "--no-realtime", "--config", str(cfg))
    client = None
    try:
        text = _banner(proc)
        assert f"OpenIGTLink: 127.0.0.1:{igtl_port}" in text, text
        client = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=igtl_port, start_now=True)
        seen: dict[str, object] = {}
        for device in ("SheathTipToProbe", "Image_Reference"):
            msg = client.wait_for_message(device, timeout=30)
            if msg is not None:
                seen[device] = msg
        assert {"SheathTipToProbe", "Image_Reference"} <= set(seen), sorted(seen)
        assert seen["SheathTipToProbe"].message_type == "TRANSFORM"
        assert seen["Image_Reference"].message_type == "IMAGE"
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=30)
    finally:
        if client is not None:
            client.stop()
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0
