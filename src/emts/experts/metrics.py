"""Driving-style measurements of the ego vehicle (what makes the experts different).

Per step (:func:`measure_step`, read from the simulator after ``env.step``):

* ``front_dist_m``: bumper-free longitudinal distance, along the ego's current lane (and its
  successor lanes), to the nearest vehicle ahead within :data:`MAX_FRONT_DIST` m; ``inf`` when
  the lane ahead is free;
* ``lane_index``: the ego's lateral lane index on its current road, and ``road``: a hashable
  id of that road.

Per episode (:func:`style_summary`): mean speed, median distance and time headway to the
front vehicle (steps with a vehicle ahead, ego moving), the share of steps with a vehicle
closer than 15 m ahead, and lane changes per 100 m / per episode (a change of lane index
while on the same road).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

MAX_FRONT_DIST = 50.0  # m; the broad-phase radius of MetaDrive's object query
CLOSE_DIST = 15.0  # m; "following closely"


def measure_step(env) -> tuple[float, int, str]:
    """(front_dist_m, lane_index, road_id) of the ego vehicle now."""
    from metadrive.policy.idm_policy import FrontBackObjects

    v = env.vehicle
    front = math.inf
    try:
        objs = [o for o in v.lidar.get_surrounding_objects(v) if getattr(o, "lane", None) is not None]
        fb = FrontBackObjects.get_find_front_back_objs(objs, v.lane, v.position, max_distance=MAX_FRONT_DIST)
        if fb.has_front_object():
            front = float(fb.front_min_distance())
    except Exception:  # MetaDrive's lane queries fail on a few junction geometries
        pass
    idx = v.lane_index
    try:
        road = f"{idx[0]}>{idx[1]}"
        lane_i = int(idx[2])
    except Exception:
        road, lane_i = "?", -1
    return front, lane_i, road


def count_lane_changes(lane_index: np.ndarray, road: list[str] | np.ndarray) -> int:
    """Lane-index changes between consecutive steps on the same road."""
    lane_index = np.asarray(lane_index)
    road = np.asarray(road)
    if len(lane_index) < 2:
        return 0
    same = road[1:] == road[:-1]
    return int(np.sum(same & (lane_index[1:] != lane_index[:-1]) & (lane_index[1:] >= 0) & (lane_index[:-1] >= 0)))


def style_summary(speed_mps: np.ndarray, front_dist_m: np.ndarray, lane_changes: int, distance_m: float) -> dict[str, Any]:
    """Style metrics of one episode (see the module docstring)."""
    speed = np.asarray(speed_mps, dtype=np.float64)
    front = np.asarray(front_dist_m, dtype=np.float64)
    has = np.isfinite(front)
    moving = speed > 1.0
    sel = has & moving
    return {
        "mean_speed_kmh": float(speed.mean() * 3.6) if len(speed) else 0.0,
        "median_front_dist_m": float(np.median(front[has])) if has.any() else float("nan"),
        "median_time_headway_s": float(np.median(front[sel] / speed[sel])) if sel.any() else float("nan"),
        "close_follow_frac": float(np.mean(front < CLOSE_DIST)) if len(front) else 0.0,
        "lane_changes": int(lane_changes),
        "lane_changes_per_100m": float(100.0 * lane_changes / distance_m) if distance_m > 1.0 else 0.0,
    }


def pool_styles(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Mean of per-episode style metrics (NaNs skipped)."""
    if not rows:
        return {}
    out = {}
    for k in rows[0]:
        vals = np.array([r[k] for r in rows], dtype=np.float64)
        vals = vals[np.isfinite(vals)]
        out[k] = float(vals.mean()) if len(vals) else float("nan")
    return out
