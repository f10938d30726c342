"""GET /api/calibration: the camera -> table calibration in effect, for the operator page.

The controller takes its calibration from the config's [calibration] at start-up, else from
the store's latest record; a `calibrate` (POST /api/calibrate, `deltacell calibrate`)
replaces it and writes a new store record (and the config file). This route reports that
one with its quality figures (rms / max residual mm, points, condition) and when it was
made (the store's time; unknown for a config-only calibration). Fitting stays in POST
/api/calibrate; this route only reads.
"""
from __future__ import annotations

import time
from typing import Any, Callable, Literal

import numpy as np
from fastapi import APIRouter, Depends
from pydantic import BaseModel, Field

#: The keys reported from a calibration record.
FIGURES = ("rms_residual_mm", "max_residual_mm", "residuals_mm", "points", "condition", "yaw_offset_deg", "mirror")


class CalibrationStateOut(BaseModel):
    calibrated: bool = Field(description="the controller has a calibration (status `calibrated`)")
    source: Literal["calibrate", "config", "store"] | None = Field(
        description="calibrate: made while this daemon runs; config: the config's [calibration] "
                    "at start-up; store: the store's latest record at start-up")
    created_at: float | None = Field(description="when it was made (unix s); null when unknown")
    rms_residual_mm: float | None
    max_residual_mm: float | None
    residuals_mm: list[float] | None
    points: int | None
    condition: float | None
    yaw_offset_deg: float | None
    mirror: bool | None
    camera_px: list[int] | None = Field(description="[width, height] of the camera image")


def _same_homography(a: Any, b: Any) -> bool:
    try:
        ha, hb = np.asarray(a, float), np.asarray(b, float)
        return ha.shape == hb.shape == (3, 3) and bool(np.allclose(ha / ha[2, 2], hb / hb[2, 2], rtol=1e-9, atol=1e-12))
    except (TypeError, ValueError, ZeroDivisionError):
        return False


def calibration_in_effect(config_cal: dict | None, stored: dict | None, started_at: float) -> dict | None:
    """The calibration the controller uses, by its rule (see the module doc), with ``source``
    and ``created_at``; None when there is none. ``config_cal``: the [calibration] section as a
    dict; ``stored``: the store's latest record (with ``created_at``, unix s); ``started_at``:
    when the controller started (unix s)."""
    stored = stored if stored and stored.get("homography") else None
    config_cal = config_cal if config_cal and config_cal.get("homography") else None
    if stored and (stored.get("created_at") or 0.0) >= started_at:
        return {**stored, "source": "calibrate"}
    if config_cal:
        if stored and _same_homography(config_cal["homography"], stored["homography"]):
            return {**stored, "source": "config"}  # written by that calibrate: its time and figures
        return {**config_cal, "source": "config", "created_at": None}
    if stored:
        return {**stored, "source": "store"}
    return None


def calibration_state(controller: Any, started_at: float) -> dict:
    """The body of GET /api/calibration for ``controller`` (a CellController or a look-alike:
    without a store or a config only the status's `calibrated` is known)."""
    calibrated = bool(controller.status().get("calibrated"))
    config = getattr(controller, "config", None)
    store = getattr(controller, "store", None)
    config_cal = config.calibration.model_dump() if config is not None else None
    stored = store.latest_calibration() if store is not None else None
    cal = calibration_in_effect(config_cal, stored, started_at) if calibrated else None
    cam = getattr(config, "camera", None)
    out: dict = {"calibrated": calibrated, "source": None, "created_at": None,
                 "camera_px": [int(cam.width_px), int(cam.height_px)] if cam is not None else None,
                 **{k: None for k in FIGURES}}
    if cal is not None:
        out.update(source=cal["source"], created_at=cal.get("created_at"),
                   **{k: cal.get(k) for k in FIGURES})
    return out


def calibration_router(controller: Any, viewer: Callable[..., Any], started_at: float | None = None) -> APIRouter:
    """The router; ``viewer``: the app's dependency admitting the viewer role."""
    router = APIRouter(tags=["points"])
    started = time.time() if started_at is None else started_at

    @router.get("/api/calibration", response_model=CalibrationStateOut)
    def get_calibration(who: Any = Depends(viewer)) -> dict:
        """The camera calibration in effect: quality figures, point count, when and where from."""
        return calibration_state(controller, started)

    return router
