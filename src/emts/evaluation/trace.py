"""``emts trace``: how a policy drives, decision by decision, and how its episodes end.

For each decision: the ego speed, the nearest car ahead in the ego's lane (gap and speed,
from MetaDrive's traffic manager: privileged, for diagnosis only) and the mean throttle and
steer of the executed actions, and for EMTS where the executed child came from (a draw from the
network's f, an expert's proposal, or a primitive), and for the styled experts what limits the
speed (``limited_by``: free road, the car in front, a cut-in, a predicted conflict; ``+curve`` when a
curve caps the target speed too). A decision *stalls* when the car stands
(< ``STOPPED_KMH``) with no car within ``FREE_ROAD_M`` ahead in its lane. A crash lists the cars within 8 m
(longitudinal and lateral offset in the ego frame, speed).
"""

from __future__ import annotations

from typing import Any, NamedTuple, Optional

import numpy as np

from emts.evaluation.evaluate import STOPPED_KMH, run_episode

FREE_ROAD_M = 20.0


class Decision(NamedTuple):
    speed_kmh: float
    front_gap_m: Optional[float]  # nearest car ahead in the ego's lane (None: none on the map)
    front_speed_kmh: Optional[float]
    throttle: float  # mean over the executed steps
    steer: float
    source: Optional[str] = None  # EMTS: where the executed child came from (network, an expert's name, primitive)
    limited_by: Optional[str] = None  # styled experts: free, front, cut-in or conflict (+curve)


def front_car(env) -> tuple[Optional[float], Optional[float]]:
    """(gap along the ego's lane in m, its speed in km/h) of the nearest car ahead within 2 m of the lane centre."""
    ego = env.vehicle
    lane = ego.lane
    s0, _ = lane.local_coordinates(ego.position)
    best = (None, None)
    for other in env.metadrive.engine.traffic_manager.vehicles:
        if other is ego:
            continue
        s, lat = lane.local_coordinates(other.position)
        if abs(lat) < 2.0 and s > s0 and (best[0] is None or s - s0 < best[0]):
            best = (float(s - s0), float(other.speed_km_h))
    return best


def neighbours(env, radius_m: float = 8.0) -> list[tuple[float, float, float]]:
    """(longitudinal m, lateral m, km/h) of the cars within ``radius_m`` of the ego, in its frame."""
    ego = env.vehicle
    h = np.asarray(ego.heading, dtype=np.float64)
    out = []
    for other in env.metadrive.engine.traffic_manager.vehicles:
        if other is ego:
            continue
        d = np.asarray(other.position, dtype=np.float64) - np.asarray(ego.position, dtype=np.float64)
        if np.linalg.norm(d) < radius_m:
            out.append((round(float(d @ h), 1), round(float(d[1] * h[0] - d[0] * h[1]), 1), round(float(other.speed_km_h))))
    return out


def is_stall(d: Decision) -> bool:
    return d.speed_kmh < STOPPED_KMH and (d.front_gap_m is None or d.front_gap_m > FREE_ROAD_M)


def trace_episode(env, agent, seed: int) -> dict[str, Any]:
    decisions: list[Decision] = []

    def record(env, action) -> None:
        a = np.asarray(action).reshape(-1, 2)
        gap, front_kmh = front_car(env)
        source = agent.chosen_source() if hasattr(agent, "chosen_source") else None
        limited_by = agent.speed_limited_by() if hasattr(agent, "speed_limited_by") else None
        decisions.append(Decision(float(env.vehicle.speed_km_h), gap, front_kmh, float(a[:, 0].mean()),
                                  float(a[:, 1].mean()), source, limited_by))

    r = run_episode(env, agent, seed, on_decision=record)
    end = "success" if r.success else "crash" if r.crash else "out_of_road" if r.out_of_road else "timeout"
    return {"seed": seed, "end": end, "route_completion": float(r.route_completion),
            "decisions": [d._asdict() for d in decisions],
            "stall_share": sum(map(is_stall, decisions)) / len(decisions),
            "crash_neighbours": neighbours(env) if r.crash else []}


def summarize_traces(episodes: list[dict]) -> dict[str, Any]:
    n = sum(len(e["decisions"]) for e in episodes)
    stalls = sum(is_stall(Decision(**d)) for e in episodes for d in e["decisions"])
    ends = [e["end"] for e in episodes]
    sources = [d.get("source") for e in episodes for d in e["decisions"] if d.get("source") is not None]
    limits = [(d["limited_by"], d["speed_kmh"] < STOPPED_KMH) for e in episodes for d in e["decisions"]
              if d.get("limited_by") is not None]
    out = {"episodes": len(episodes), "decisions": n, "stall_share": stalls / max(n, 1),
            "chosen_source_share": {s: sources.count(s) / len(sources) for s in sorted(set(sources))},
            "mean_speed_kmh": float(np.mean([d["speed_kmh"] for e in episodes for d in e["decisions"]])) if n else 0.0,
            "ends": {k: ends.count(k) for k in ("success", "crash", "out_of_road", "timeout")}}
    if limits:  # share of decisions by what limits the speed, and standing still by the same
        kinds = sorted({k for k, _ in limits})
        out["limited_by_share"] = {k: sum(1 for x, _ in limits if x == k) / len(limits) for k in kinds}
        out["standing_by_share"] = {k: sum(1 for x, st in limits if x == k and st) / len(limits) for k in kinds}
    return out
