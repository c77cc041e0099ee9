"""Snapshot (SI) -> JSON-ready dictionaries in millimetres, shared by REST, stream and console.

The control loop publishes frozen :class:`server.loop.Snapshot` objects in SI units; this
module is the only place that turns one into the API's millimetre representation, so
``GET /api/state``, ``WS /api/stream`` and the dashboard all show the same numbers.
The work per call is small (a few dozen floats), because it runs in the same process as
the control loop and shares the GIL with it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

__all__ = ["MM", "state_dict", "point2", "point3", "loop_dict", "limits_dict", "regions_list"]

MM = 1e3
"""Metres -> millimetres."""


def _f(v: Any) -> float | None:
    """A finite float or None (JSON has no NaN)."""
    if v is None:
        return None
    try:
        x = float(v)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def point2(p: Any) -> dict[str, float] | None:
    """``(x, y)`` [m] -> ``{"x_mm", "y_mm"}``; None stays None."""
    if p is None:
        return None
    a = np.asarray(p, dtype=float).reshape(-1)
    if a.size < 2 or not np.all(np.isfinite(a[:2])):
        return None
    return {"x_mm": float(a[0] * MM), "y_mm": float(a[1] * MM)}


def point3(p: Any) -> dict[str, float] | None:
    """``(x, y, z)`` [m] -> ``{"x_mm", "y_mm", "z_mm"}``; None stays None."""
    if p is None:
        return None
    a = np.asarray(p, dtype=float).reshape(-1)
    if a.size < 3 or not np.all(np.isfinite(a[:3])):
        return None
    return {"x_mm": float(a[0] * MM), "y_mm": float(a[1] * MM), "z_mm": float(a[2] * MM)}


def _get(obj: Any, name: str, default: Any = None) -> Any:
    if isinstance(obj, Mapping):
        return obj.get(name, default)
    return getattr(obj, name, default)


def regions_list(regions: Any) -> list[dict[str, Any]]:
    """``{id: (M, 2) vertices [m]}`` -> ``[{"id", "vertices_mm"}]`` sorted by id."""
    out = []
    items = regions.items() if isinstance(regions, Mapping) else enumerate(regions or ())
    for rid, verts in items:
        v = np.asarray(getattr(verts, "vertices", verts), dtype=float) * MM
        out.append({"id": str(rid), "vertices_mm": [(float(x), float(y)) for x, y in v]})
    out.sort(key=lambda r: str(r["id"]))
    return out


def limits_dict(limits: Any, cfg_limits: Any) -> dict[str, float]:
    """Active limits (SI) and the configured maxima -> millimetre dictionary."""
    pos = _f(_get(limits, "position_max")) if limits is not None else None
    spd = _f(_get(limits, "speed_max")) if limits is not None else None
    hw_pos = float(cfg_limits.position_max)
    hw_spd = float(cfg_limits.speed_max)
    return {
        "position_max_mm": (pos if pos is not None else hw_pos) * MM,
        "speed_max_mm_s": (spd if spd is not None else hw_spd) * MM,
        "hardware_position_max_mm": hw_pos * MM,
        "hardware_speed_max_mm_s": hw_spd * MM,
    }


def _ms(v: Any) -> float | None:
    x = _f(v)
    return None if x is None else x * 1e3


def loop_dict(stats: Any) -> dict[str, Any]:
    """Loop statistics (seconds) -> milliseconds dictionary (tolerates a missing field)."""
    if stats is None:
        return {"rate_hz": None, "jitter_p99_ms": None, "overruns": 0, "stages_ms": {}}
    stages = _get(stats, "stages", None)
    if stages is None:
        stages = _get(stats, "stage_mean", None)
    stages_ms = {}
    if isinstance(stages, Mapping):
        for k, v in stages.items():
            ms = _ms(v)
            if ms is not None:
                stages_ms[str(k)] = ms
    return {
        "rate_hz": _f(_get(stats, "rate")),
        "jitter_p99_ms": _ms(_get(stats, "jitter_p99")),
        "overruns": int(_get(stats, "overruns", 0) or 0),
        "cycle_p99_ms": _ms(_get(stats, "cycle_p99")),
        "stages_ms": stages_ms,
        "latency_ms": _ms(_get(stats, "latency")),
    }


def _detection(det: Any) -> dict[str, Any] | None:
    if det is None:
        return None
    out: dict[str, Any] = {"found": bool(_get(det, "found", False))}
    for name in ("x_px", "y_px", "radius_px", "confidence"):
        out[name] = _f(_get(det, name))
    inl = _get(det, "inliers")
    out["inliers"] = int(inl) if isinstance(inl, (int, np.integer)) else None
    reason = _get(det, "reason")
    out["reason"] = None if reason is None else str(reason)
    return out


def _truth(truth: Any) -> dict[str, Any] | None:
    """Simulator ground truth -> millimetres (lengths only; motor/tendon angles left out)."""
    if not truth:
        return None
    truth = dict(truth)
    out: dict[str, Any] = {"t_s": _f(truth.get("t"))}
    for key in ("tip", "tip_sheath", "valve"):
        v = truth.get(key)
        if v is not None:
            a = np.asarray(v, dtype=float).reshape(-1)
            out[f"{key}_mm"] = [float(x * MM) for x in a] if np.all(np.isfinite(a)) else None
    for key in ("stage_z", "out_of_plane"):
        x = _f(truth.get(key))
        out[f"{key}_mm"] = None if x is None else x * MM
    return out


def _transitions(tr: Any) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = []
    for item in list(tr or ())[-20:]:
        if isinstance(item, Mapping):
            out.append({str(k): (v if isinstance(v, (int, float, str, bool)) or v is None else str(v))
                        for k, v in item.items()})
        elif isinstance(item, (tuple, list)):
            out.append({"entry": [x if isinstance(x, (int, float, str, bool)) else str(x) for x in item]})
        else:
            fields = getattr(item, "__dataclass_fields__", None)
            if fields:
                out.append({k: (getattr(item, k) if isinstance(getattr(item, k), (int, float, str, bool))
                                else str(getattr(item, k))) for k in fields})
            else:
                out.append({"entry": str(item)})
    return out


def state_dict(snap: Any, cfg: Any) -> dict[str, Any]:
    """The ``GET /api/state`` body for one snapshot (see :class:`server.api.schemas.StateOut`).

    Parameters
    ----------
    snap : server.loop.Snapshot
        Frozen snapshot, SI units.
    cfg : rads_core.config.RadsConfig
        Configuration (for the hardware limits).
    """
    estimate = point3(_get(snap, "estimate")) or {"x_mm": 0.0, "y_mm": 0.0, "z_mm": 0.0}
    reference = point2(_get(snap, "reference")) or {"x_mm": 0.0, "y_mm": 0.0}
    desired = point2(_get(snap, "desired")) or {"x_mm": 0.0, "y_mm": 0.0}
    valve = point2(_get(snap, "valve_target"))
    err = math.hypot(estimate["x_mm"] - reference["x_mm"], estimate["y_mm"] - reference["y_mm"])
    faults = _get(snap, "faults") or ()
    traj = _get(snap, "trajectory")
    if isinstance(traj, Mapping):
        traj = traj.get("kind")
    command = _get(snap, "command")
    stage = None
    if command is not None:
        q = np.asarray(command, dtype=float).reshape(-1)
        stage = _f(q[2] * MM) if q.size >= 3 else None
    return {
        "time_s": float(_get(snap, "t", 0.0)),
        "cycle": int(_get(snap, "cycle", 0)),
        "mode": str(getattr(_get(snap, "mode", "idle"), "value", _get(snap, "mode", "idle"))),
        "hold_reason": None if _get(snap, "hold_reason") is None else str(_get(snap, "hold_reason")),
        "measured_tip_mm": point2(_get(snap, "measured")),
        "estimated_tip_mm": estimate,
        "reference_mm": reference,
        "desired_mm": desired,
        "valve_target_mm": valve,
        "valve_compensation": bool(_get(snap, "valve_enabled", False)),
        "error_mm": err,
        "regions": regions_list(_get(snap, "regions") or {}),
        "limits": limits_dict(_get(snap, "limits"), cfg.limits),
        "loop": loop_dict(_get(snap, "loop_stats")),
        "faults": [str(f) for f in faults],
        "transitions": _transitions(_get(snap, "transitions")),
        "trajectory": None if traj is None else str(traj),
        "stage_z_mm": stage,
        "events": [str(e) for e in list(_get(snap, "events") or ())[-10:]],
        "detection": _detection(_get(snap, "detection")),
        "truth": _truth(_get(snap, "truth")),
    }
