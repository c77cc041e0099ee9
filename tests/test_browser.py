"""Real browser: headless Debian Chromium (Playwright) against a running console process.

One :class:`server.service.ConsoleProcess` (simulator backend, real-time loop, uvicorn and
viser on free ports) serves both pages. The tests toggle valve compensation from each
page, check the change through the REST API, press E-STOP and save screenshots to the
artefact directory (``$RADS_TEST_ARTIFACTS`` or ``<tmp>/rads-test-artifacts``; printed).

Chromium missing is a failure with a clear message, never a skip.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import httpx
import pytest

from rads_core.config import RadsConfig, replace
from server.service import ConsoleProcess, build_service

pytestmark = pytest.mark.browser

CHROMIUM = "/usr/bin/chromium"
ARGS = [
    "--no-sandbox", "--headless=new", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
    "--disable-gpu", "--no-first-run", "--disable-background-networking",
    "--disable-component-update", "--disable-sync",
]
TOKEN = "browser-test-token-7"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def artifacts_dir() -> Path:
    d = Path(os.environ.get("RADS_TEST_ARTIFACTS") or Path(tempfile.gettempdir()) / "rads-test-artifacts")
    d.mkdir(parents=True, exist_ok=True)
    return d


@pytest.fixture(scope="module")
def console():
    cfg = replace(RadsConfig(), plant={"dropout_rate": 0.0})
    service, backend = build_service(cfg, seed=3)
    # realtime=False: no real-time scheduling inside the test session (timing is measured
    # by `rads bench console`, not by tests)
    proc = ConsoleProcess(service, cfg, token=TOKEN, api_port=0, console_port=0,
                          on_close=backend.close, realtime=False)
    proc.start()
    try:
        yield proc
    finally:
        proc.stop()


@pytest.fixture(scope="module")
def browser():
    if not Path(CHROMIUM).exists():
        pytest.fail(
            f"Chromium not found at {CHROMIUM}: install Debian's package "
            "(apt-get install -y chromium; .ci/run does this) to run the browser tests"
        )
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        try:
            yield b
        finally:
            b.close()


def api_state(proc: ConsoleProcess) -> dict:
    return httpx.get(f"{proc.api_url}/api/state", timeout=5.0).json()


def wait_for(predicate, timeout: float = 20.0, what: str = "condition"):
    deadline = time.monotonic() + timeout
    last = None
    while time.monotonic() < deadline:
        last = predicate()
        if last:
            return last
        time.sleep(0.1)
    raise AssertionError(f"timed out after {timeout} s waiting for {what} (last: {last!r})")


def reset_to_idle(proc: ConsoleProcess) -> None:
    if api_state(proc)["mode"] in ("estop", "fault"):
        assert httpx.post(f"{proc.api_url}/api/reset", headers=AUTH).status_code == 200
    wait_for(lambda: api_state(proc)["mode"] == "idle", what="idle")


def test_dashboard_toggles_valve_and_estops(console, browser):
    out = artifacts_dir()
    print(f"\nbrowser artefacts: {out}")
    reset_to_idle(console)
    page = browser.new_page(viewport={"width": 1440, "height": 900})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(f"{console.api_url}/#token={TOKEN}")
    page.wait_for_function("document.getElementById('conn').textContent.includes('live')", timeout=20000)
    page.wait_for_function(
        "() => { const i = document.getElementById('frame'); return i.complete && i.naturalWidth > 0; }",
        timeout=20000)
    assert page.locator("[data-testid=mode]").inner_text() == "IDLE"
    # the token was taken from the URL fragment and removed from the address bar
    assert TOKEN not in page.url

    # start tracking and move r_d from the page
    page.click("#btn-start")
    wait_for(lambda: api_state(console)["mode"] in ("tracking", "hold"), what="tracking")
    page.fill("#dx", "2.0")
    page.fill("#dy", "-1.5")
    page.click("#desired-form button[type=submit]")
    wait_for(lambda: api_state(console)["desired_mm"]["x_mm"] == pytest.approx(2.0), what="desired x")

    before = api_state(console)["valve_compensation"]
    page.click(".switch")
    wait_for(lambda: api_state(console)["valve_compensation"] is (not before), what="valve toggled")
    page.wait_for_function(
        f"document.getElementById('ahv').checked === {'false' if before else 'true'}", timeout=10000)
    time.sleep(1.5)  # let the plot and frame fill in
    page.screenshot(path=str(out / "dashboard_tracking.png"))

    page.click("[data-testid=estop]")
    wait_for(lambda: api_state(console)["mode"] == "estop", what="estop")
    page.wait_for_function("document.getElementById('mode').textContent === 'ESTOP'", timeout=10000)
    page.screenshot(path=str(out / "dashboard_estop.png"))
    assert console.service.actuators.enabled is False
    assert not errors, errors
    page.close()


def test_dashboard_without_token_cannot_change_anything(console, browser):
    reset_to_idle(console)
    before = api_state(console)
    page = browser.new_page()
    page.goto(f"{console.api_url}/")
    page.evaluate("sessionStorage.clear()")
    page.reload()
    page.wait_for_function("document.getElementById('conn').textContent.includes('live')", timeout=20000)
    page.click("[data-testid=estop]")
    page.wait_for_function("document.getElementById('msg').textContent.includes('refused')", timeout=10000)
    assert "401" in page.locator("#msg").inner_text() or "token" in page.locator("#msg").inner_text()
    time.sleep(0.3)
    after = api_state(console)
    assert after["mode"] == before["mode"] == "idle"
    page.close()


def test_3d_console_toggles_valve_and_estops(console, browser):
    out = artifacts_dir()
    reset_to_idle(console)
    page = browser.new_page(viewport={"width": 1440, "height": 900})
    page.goto(console.console_url)
    # viser's text inputs do not tie their <label for> to the input: find it by the row
    token_box = page.locator(
        "xpath=//label[text()='Access token']/ancestor::div[contains(@class,'mantine-Flex-root')][1]//input")
    token_box.wait_for(timeout=30000)
    page.locator("canvas").first.wait_for(timeout=30000)

    # locked: a click on E-STOP does nothing
    page.get_by_role("button", name="E-STOP").click()
    time.sleep(0.5)
    assert api_state(console)["mode"] == "idle"

    token_box.fill(TOKEN)
    token_box.press("Enter")
    page.get_by_text("Unlocked").wait_for(timeout=10000)

    # draw a forbidden region by clicking three points on the image plane, then close it
    n_regions = len(api_state(console)["regions"])
    page.get_by_text("Forbidden regions").click()
    page.get_by_label("Draw on image plane (this browser)").click()
    time.sleep(0.5)
    for x, y in [(450, 330), (560, 330), (520, 430)]:
        page.mouse.click(x, y)
        time.sleep(0.5)
    page.get_by_role("button", name="Close").click()
    regions = wait_for(lambda: api_state(console)["regions"][n_regions:], what="region drawn in 3D")
    assert len(regions[0]["vertices_mm"]) == 3
    page.get_by_label("Draw on image plane (this browser)").click()

    before = api_state(console)["valve_compensation"]
    page.get_by_label("Valve compensation").click()
    wait_for(lambda: api_state(console)["valve_compensation"] is (not before), what="valve toggled from 3D console")

    page.get_by_role("button", name="Start").click()
    wait_for(lambda: api_state(console)["mode"] in ("tracking", "hold"), what="tracking from 3D console")
    time.sleep(3.0)  # scene, trail and plots fill in (software WebGL is slow)
    page.screenshot(path=str(out / "console3d_tracking.png"))

    page.get_by_role("button", name="E-STOP").click()
    wait_for(lambda: api_state(console)["mode"] == "estop", what="estop from 3D console")
    page.get_by_text("ESTOP").first.wait_for(timeout=10000)
    time.sleep(0.5)
    page.screenshot(path=str(out / "console3d_estop.png"))
    page.close()


def test_two_browsers_see_the_same_state(console, browser):
    reset_to_idle(console)
    a = browser.new_page()
    b = browser.new_page()
    for p in (a, b):
        p.goto(f"{console.api_url}/")
        p.wait_for_function("document.getElementById('conn').textContent.includes('live')", timeout=20000)
    assert httpx.put(f"{console.api_url}/api/desired", json={"x_mm": -3.0, "y_mm": 2.0},
                     headers=AUTH).status_code == 200
    for p in (a, b):
        p.wait_for_function("document.getElementById('p-des-x').textContent === '-3.00'", timeout=10000)
    a.close()
    b.close()
