"""Property-based fuzzing of the REST API's OpenAPI spec with schemathesis (issue 7).

The application is E's ``create_app`` around a simulated control service (SimWorld on a
simulated clock, stepped once after every request so queued commands are applied at the
cycle boundary). Bounded runs (a few examples per operation, no deadline):

* positive cases (schema-valid requests, with the token): never a 5xx, and the loop never
  ends a cycle in the catch-all ``exception`` fault;
* negative cases (requests the schema forbids, with the token): always a 4xx, and
  nothing an operator command can change has changed;
* the same schema-valid writes without the token: 401 and nothing changed.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, settings
from schemathesis import GenerationMode

from rads_core.config import RadsConfig, replace
from server.api import create_app
from server.clock import SimClock
from server.service import build_service

TOKEN = "fuzz-token-5f1c2b9a7d"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
RECORDINGS = Path(__file__).resolve().parent / "_fuzz_recordings_do_not_exist"

_cfg = replace(RadsConfig(), plant={"use_images": False, "dropout_rate": 0.0})
SERVICE, BACKEND = build_service(_cfg, clock=SimClock(), seed=2)
SERVICE.run_steps(2)
APP = create_app(SERVICE, token=TOKEN, recordings_dir=RECORDINGS)

CLIENT = TestClient(APP, client=("127.0.0.1", 50999))

schema = schemathesis.openapi.from_asgi("/openapi.json", APP)
schema.config.generation.update(modes=[GenerationMode.POSITIVE], max_examples=8)
schema.config.phases.update(phases=["examples", "fuzzing"])

FUZZ = settings(max_examples=8, deadline=None, derandomize=True, database=None,
                suppress_health_check=list(HealthCheck))

_seen_exception_faults: set[int] = set()


def fingerprint() -> str:
    """Everything an operator command can change (applied and pending), canonical JSON."""
    snap = SERVICE.run_steps(1)
    return json.dumps({"settings": SERVICE.settings.to_dict(), "mode": str(snap.mode),
                       "regions": sorted(snap.regions)}, sort_keys=True)


def _no_exception_fault() -> None:
    for tr in SERVICE.supervisor.transitions:
        if tr.cause == "exception" and id(tr) not in _seen_exception_faults:
            _seen_exception_faults.add(id(tr))
            raise AssertionError(f"a request made the loop raise: {tr.message}")


def _ensure_running_state() -> None:
    """Keep the loop in a state where most commands apply (tracking), whatever the last
    case did (an e-stop, a reset)."""
    mode = str(SERVICE.snapshot().mode)
    if mode in ("estop", "fault"):
        from server.commands import Reset

        SERVICE.submit(Reset(source="fuzz"))
        SERVICE.run_steps(1)


def send(case: Any, headers: dict[str, str]) -> Any:
    """Send a schemathesis case through one persistent test client (schemathesis's own
    ASGI transport starts a new client and event-loop thread per request)."""
    kw = case.as_transport_kwargs(base_url="http://testserver", headers=headers)
    method, url = kw.pop("method"), kw.pop("url")
    body: dict[str, Any] = {}
    if "json" in kw:
        body["json"] = kw.pop("json")
    if "data" in kw:
        data = kw.pop("data")
        body["content" if isinstance(data, (bytes, str)) else "data"] = data
    if "files" in kw:
        body["files"] = kw.pop("files")
    return CLIENT.request(method, url, headers=kw.get("headers"), params=kw.get("params") or None,
                          **body)


def _body(response: Any) -> str:
    try:
        return response.text[:300]
    except Exception:  # noqa: BLE001
        return "?"


@schema.include(method=["GET", "PUT", "POST", "DELETE"]).parametrize()
@FUZZ
def test_valid_requests_never_5xx(case: Any) -> None:
    _ensure_running_state()
    response = send(case, AUTH)
    assert response.status_code < 500, f"{case.method} {case.path}: {response.status_code} {_body(response)}"
    SERVICE.run_steps(1)
    _no_exception_fault()


negative = schemathesis.openapi.from_asgi("/openapi.json", APP)
negative.config.generation.update(modes=[GenerationMode.NEGATIVE], max_examples=6)
# coverage: boundary values, wrong types, missing fields, unexpected methods; fuzzing: random
negative.config.phases.update(phases=["coverage", "fuzzing"])
unauth = schemathesis.openapi.from_asgi("/openapi.json", APP)
unauth.config.generation.update(modes=[GenerationMode.POSITIVE], max_examples=3)
unauth.config.phases.update(phases=["fuzzing"])

#: Operations with a request body or a path parameter: the ones a request can get wrong
#: (the mode commands take nothing; an extra header on them is not an invalid request).
WITH_INPUT = r"^/api/(desired|ahv|regions|limits|trajectory)$"


@negative.include(method=["PUT", "POST", "DELETE"], path_regex=WITH_INPUT).parametrize()
@FUZZ
def test_invalid_requests_are_4xx_and_change_nothing(case: Any) -> None:
    _ensure_running_state()
    before = fingerprint()
    response = send(case, AUTH)
    assert 400 <= response.status_code < 500, (
        f"{case.method} {case.formatted_path} with {case.body!r}: {response.status_code} {_body(response)}")
    assert TOKEN not in response.text
    assert fingerprint() == before, f"{case.method} {case.path} changed the state"
    _no_exception_fault()


@unauth.include(method=["PUT", "POST", "DELETE"]).parametrize()
@settings(FUZZ, max_examples=3)
def test_writes_without_the_token_are_401_and_change_nothing(case: Any) -> None:
    _ensure_running_state()
    before = fingerprint()
    for headers in ({}, {"Authorization": "Bearer wrong-token-123"}, {"Authorization": TOKEN},
                    {"Authorization": f"Basic {TOKEN}"}):
        response = send(case, headers)
        assert response.status_code == 401, f"{case.method} {case.path}: {response.status_code}"
        assert TOKEN not in response.text
    assert fingerprint() == before


def teardown_module() -> None:
    CLIENT.close()
    BACKEND.close()
