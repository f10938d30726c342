"""Schemathesis against the daemon API's own OpenAPI description: zero 5xx, every answer as documented.

The real app (auth, Host/Origin guard, lock, validation, error handlers) over the
fake controller, in process (ASGI). Every operation gets generated requests with an
operator token, a same-origin Origin and the control lock's id, so the fuzzing gets
past authentication into validation and the controller; schemathesis' checks then
require no server error and status code, content type, headers and body as the
description says. The example count stays modest so CI stays fast.
"""
import tempfile
from pathlib import Path

import schemathesis
from hypothesis import HealthCheck, settings

from _fake_cell import FakeCell
from controller.api.app import ApiSettings, build_api
from controller.api.auth import TokenStore
from controller.api.lock import ControlLock

OP = "operator-token-0123456789abcdef"
PORT = 8765
BASE = f"http://127.0.0.1:{PORT}"


class _FrozenClock:
    """The lock's clock: the test's lease never runs out, however slow the machine."""

    def __call__(self) -> float:
        return 1000.0


_static = Path(tempfile.mkdtemp(prefix="deltacell-schemathesis-"))
(_static / "index.html").write_text("<!doctype html><title>deltacell</title>")
LOCK = ControlLock(5.0, clock=_FrozenClock())
LOCK_ID = LOCK.acquire("schemathesis").lock_id
APP = build_api(FakeCell(), TokenStore({OP: "operator"}),
                ApiSettings(lock_lease_s=5.0, jog_lease_s=0.1, tcp_host="127.0.0.1", tcp_port=PORT,
                            static_dir=_static), lock=LOCK)
schema = schemathesis.openapi.from_asgi("/openapi.json", APP.fastapi)
HEADERS = {"Authorization": f"Bearer {OP}", "Origin": BASE, "X-Deltacell-Lock": LOCK_ID}


@schema.parametrize()
@settings(max_examples=12, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much,
                                 HealthCheck.function_scoped_fixture])
def test_api_answers_as_documented(case):
    if case.path == "/api/events":  # a live stream: end a valid one after a few events (its documented knob)
        limit = str((case.query or {}).get("limit", "3"))
        if limit.isdigit() and int(limit) >= 1:
            case.query = {**(case.query or {}), "limit": min(int(limit), 3)}
    case.call_and_validate(base_url=BASE, headers=HEADERS, app=APP)
