"""JSON for what the controller hands out: numpy values become lists/numbers, NaN/inf become null.

Browsers' JSON.parse refuses NaN, and Starlette refuses to encode it; the
controller's views (acquisition, plan, events) may carry either.
"""
from __future__ import annotations

import json
import math
from typing import Any


def _plain(obj: Any) -> Any:
    if hasattr(obj, "tolist"):  # numpy arrays and scalars
        return obj.tolist()
    if hasattr(obj, "value") and hasattr(obj, "name"):  # enums
        return obj.value
    if isinstance(obj, (set, frozenset, tuple)):
        return list(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON-able")


def _finite(obj: Any) -> Any:
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_finite(v) for v in obj]
    return obj


def to_json(obj: Any) -> str:
    """Compact JSON text of ``obj``; non-finite numbers as null."""
    try:
        return json.dumps(obj, default=_plain, allow_nan=False, separators=(",", ":"))
    except ValueError:  # a NaN or infinity somewhere
        return json.dumps(_finite(json.loads(json.dumps(obj, default=_plain))), separators=(",", ":"))
