"""GET /api/calibration (controller/api/calibration_routes.py): which calibration is in effect,
by the controller's rule, and the route over the real API with a stand-in cell."""
from __future__ import annotations

import time

import httpx
import pytest

from controller import calibration
from controller.api.calibration_routes import calibration_in_effect

H1 = [[2.0, 0.0, -500.0], [0.0, -2.0, 500.0], [0.0, 0.0, 1.0]]
H2 = [[2.1, 0.0, -510.0], [0.0, -2.1, 510.0], [0.0, 0.0, 1.0]]


def record(h, at, points=9, rms=0.2):
    return {"homography": h, "created_at": at, "points": points, "rms_residual_mm": rms}


def test_a_calibration_made_since_start_up_is_in_effect():
    got = calibration_in_effect({"homography": H1, "points": 5}, record(H2, at=200.0, points=7), started_at=100.0)
    assert got["source"] == "calibrate" and got["points"] == 7 and got["created_at"] == 200.0


def test_the_config_wins_at_start_up_over_an_older_store_record():
    got = calibration_in_effect({"homography": H1, "points": 5, "rms_residual_mm": 0.4}, record(H2, at=50.0),
                                started_at=100.0)
    assert got["source"] == "config" and got["points"] == 5 and got["created_at"] is None


def test_a_config_written_by_a_calibrate_gets_that_calibrates_time_and_figures():
    scaled = [[v * 3.0 for v in row] for row in H1]  # the same homography up to scale
    got = calibration_in_effect({"homography": scaled, "points": 9}, record(H1, at=50.0, points=9, rms=0.11),
                                started_at=100.0)
    assert got["source"] == "config" and got["created_at"] == 50.0 and got["rms_residual_mm"] == 0.11


def test_without_a_config_calibration_the_store_record_is_used_and_none_without_either():
    assert calibration_in_effect({"homography": None}, record(H1, at=50.0), 100.0)["source"] == "store"
    assert calibration_in_effect({"homography": None}, None, 100.0) is None
    assert calibration_in_effect(None, {"homography": None, "created_at": 200.0}, 100.0) is None


@pytest.fixture
def served():
    from test_gui_browser_fake_cell import FakeGuiCell, serve_gui

    s = serve_gui(FakeGuiCell())
    yield s
    s.close()


def test_route_reports_the_record_then_a_new_calibration(served):
    from test_gui_browser_fake_cell import fake_calibration_rows

    auth = {"Authorization": "Bearer " + "v" * 32}
    got = httpx.get(served.base + "/api/calibration", headers=auth, timeout=10)
    assert got.status_code == 200, got.text
    doc = got.json()
    assert doc["calibrated"] and doc["source"] == "store" and doc["points"] == 9 and doc["camera_px"] == [500, 500]
    assert doc["created_at"] < time.time() - 1000
    before = time.time()
    served.cell.store.put_calibration(calibration.fit(fake_calibration_rows()[:6], (500, 500)).to_json())
    doc = httpx.get(served.base + "/api/calibration", headers=auth, timeout=10).json()
    assert doc["source"] == "calibrate" and doc["points"] == 6 and doc["created_at"] >= before
    assert len(doc["residuals_mm"]) == 6
    assert httpx.get(served.base + "/api/calibration", timeout=10).status_code == 401
