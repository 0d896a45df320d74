"""Fit :class:`~emts.motion.bicycle.BicycleParams` to MetaDrive's default vehicle.

``emts skills calibrate`` records open-loop trials (:mod:`emts.motion.metadrive_rollout`) from
random speeds in 0..22 m/s with random control sequences inside a driving envelope (steering
bounded by a lateral acceleration drawn in 1..8 m/s^2; constant, piecewise-constant,
sinusoidal, lane-change pulses and smooth random controls), fits the parameters by least
squares on 10-step open-loop predictions (torch LBFGS through :func:`rollout_torch`) and
reports one-step and 10-step prediction errors on trials from held-out scenario seeds.

Trials in which the vehicle slides (velocity direction more than ``SLIP_LIMIT`` rad from the
heading: hard braking while cornering makes MetaDrive's car spin) or leaves the road are
outside any kinematic model; they are counted and excluded.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any, Callable

import numpy as np

from emts.motion.bicycle import DEFAULT_PARAMS, BicycleParams, rollout_np

SLIP_LIMIT = 0.15  # rad
#: Parameters the fit adjusts (the rest are MetaDrive facts: dt, wheelbase, v_max).
FIT_NAMES = ("cg_to_rear", "max_steer", "max_lat_accel", "accel_gain", "coast_decel", "brake_gain",
             "brake_limit", "brake_limit_slope", "turn_drag")
N_TAPS = 4


def random_controls(rng: np.random.Generator, T: int, v0: float, wheelbase: float = 2.469,
                    max_steer: float = 0.6981) -> np.ndarray:
    """One random ``[T, 2]`` control sequence (emts order) suited to initial speed ``v0``."""
    a_lat = rng.uniform(1.0, 8.0)
    kappa = min(math.tan(max_steer) / wheelbase, a_lat / max(v0, 1.0) ** 2)
    smax = min(1.0, math.atan(kappa * wheelbase) / max_steer)

    def thr() -> float:
        u = rng.random()
        if u < 0.1:
            return 0.0
        return float(rng.uniform(-1, 1) if u < 0.55 else rng.uniform(-0.3, 0.4))

    def st() -> float:
        return float(rng.choice([-1.0, 1.0]) * smax * rng.random() ** 1.5)

    kind = rng.integers(5)
    t = np.arange(T)
    if kind == 0:
        a = np.tile([thr(), st()], (T, 1))
    elif kind == 1:
        k = int(rng.integers(3, 8))
        a = np.concatenate([np.tile([thr(), st()], (k, 1)) for _ in range(-(-T // k))])[:T]
    elif kind == 2:
        f, ph = rng.uniform(0.2, 1.5), rng.uniform(0, 2 * np.pi)
        th = np.clip(thr() + rng.uniform(-0.02, 0.02) * t, -1, 1)
        a = np.stack([th, st() * np.sin(2 * np.pi * f * t * 0.1 + ph)], -1)
    elif kind == 3:  # lane-change-like pulse: +A for n1 steps, -A for n2, then straight
        n1, n2, start = int(rng.integers(2, 8)), int(rng.integers(2, 8)), int(rng.integers(0, 5))
        A = st()
        s = np.zeros(T)
        s[start:start + n1] = A
        s[start + n1:start + n1 + n2] = -A
        a = np.stack([np.full(T, thr()), s], -1)
    else:  # smooth random
        th = np.clip(np.cumsum(rng.normal(0, 0.15, T)) + thr(), -1, 1)
        s = np.clip(np.cumsum(rng.normal(0, 0.25 * smax, T)), -smax, smax)
        a = np.stack([th, s], -1)
    return np.clip(a, -1.0, 1.0).astype(np.float32)


def collect(n_trials: int, T: int = 20, seed: int = 0, scenario_seed: int = 0, num_scenarios: int = 50,
            pin_dynamics: dict | None = None, trials_per_scenario: int = 25,
            progress: Callable[[int], None] | None = None) -> dict[str, np.ndarray]:
    """Record ``n_trials`` open-loop trials; returns arrays ``actions [N,T,2]``, ``states
    [N,T+1,4]`` (start frame), ``valid [N]``, ``slip [N]`` (max |slip| rad), ``engine``, ``brake``."""
    from emts.motion.metadrive_rollout import MetaDriveRollouts

    rng = np.random.default_rng(seed)
    out: dict[str, list] = {k: [] for k in ("actions", "states", "valid", "slip", "engine", "brake")}
    with MetaDriveRollouts(seed=scenario_seed, num_scenarios=num_scenarios, pin_dynamics=pin_dynamics) as sim:
        for i in range(n_trials):
            if i and i % trials_per_scenario == 0:
                sim.next_scenario()
            v0 = float(rng.uniform(0.0, 22.0))
            tr = sim.run(v0, random_controls(rng, T, v0))
            out["actions"].append(tr.actions)
            out["states"].append(tr.states)
            out["valid"].append(tr.valid)
            out["slip"].append(max_slip(tr.states))
            out["engine"].append(tr.engine_force)
            out["brake"].append(tr.brake_force)
            if progress is not None:
                progress(1)
    return {k: np.asarray(v) for k, v in out.items()}


def max_slip(states: np.ndarray, min_speed: float = 2.0) -> float:
    """Largest angle between the direction of travel and the heading over a trial [rad]."""
    dp = np.diff(states[:, :2], axis=0)
    moving = states[1:, 3] > min_speed
    if not moving.any():
        return 0.0
    ang = np.arctan2(dp[:, 1], dp[:, 0])
    mid = 0.5 * (states[:-1, 2] + states[1:, 2])
    slip = np.abs((ang - mid + np.pi) % (2 * np.pi) - np.pi)
    return float(slip[moving].max())


def usable(data: dict[str, np.ndarray]) -> np.ndarray:
    return data["valid"].astype(bool) & (data["slip"] <= SLIP_LIMIT)


def _windows(data: dict[str, np.ndarray], horizon: int, starts=(0, 5, 10)):
    """``(state0 [M,4], actions [M,H,2], prev_steer [M,K] or None, targets [M,H,4])`` per start."""
    A, S = data["actions"], data["states"]
    for k in starts:
        if k + horizon > A.shape[1]:
            continue
        yield k, S[:, k], A[:, k:k + horizon], (A[:, :k, 1] if k > 0 else None), S[:, k + 1:k + 1 + horizon]


def fit(data: dict[str, np.ndarray], init: BicycleParams = DEFAULT_PARAMS, horizon: int = 10,
        iters: int = 6, log: Callable[[str], None] | None = None) -> BicycleParams:
    """Least-squares fit of :data:`FIT_NAMES` and the steering FIR on 10-step open-loop windows.

    Loss per step: squared position error [m^2] + (5 m/rad * heading error)^2 + (0.7 s * speed error)^2.
    """
    import torch

    from emts.motion.bicycle import rollout_torch

    keep = usable(data)
    sub = {k: v[keep] for k, v in data.items()}
    dt = torch.float64
    wins = [(torch.tensor(s0, dtype=dt), torch.tensor(a, dtype=dt), None if pv is None else torch.tensor(pv, dtype=dt),
             torch.tensor(tg, dtype=dt)) for _, s0, a, pv, tg in _windows(sub, horizon)]
    # Positive parameters through log; steering FIR through a softmax.
    logs = {k: torch.tensor(math.log(max(float(getattr(init, k)), 1e-3)), dtype=dt, requires_grad=True) for k in FIT_NAMES}
    taps0 = np.asarray(list(init.steer_response) + [1e-3] * (N_TAPS - len(init.steer_response)))[:N_TAPS]
    taps = torch.tensor(np.log(np.maximum(taps0, 1e-3)), dtype=dt, requires_grad=True)

    def params() -> BicycleParams:
        kw = {k: logs[k].exp() for k in FIT_NAMES}
        return dataclasses.replace(init, **kw, steer_response=tuple(torch.softmax(taps, 0)))

    def loss_fn():
        p = params()
        total = 0.0
        for s0, a, pv, tg in wins:
            err = rollout_torch(s0, a, p, prev_steer=pv) - tg
            total = total + ((err[..., :2] ** 2).sum(-1) + 25.0 * err[..., 2] ** 2 + 0.5 * err[..., 3] ** 2).mean()
        return total / len(wins)

    opt = torch.optim.LBFGS(list(logs.values()) + [taps], lr=1.0, max_iter=100, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = loss_fn()
        loss.backward()
        return loss

    for it in range(iters):
        t0 = time.time()
        loss = float(opt.step(closure).detach())
        if log:
            log(f"fit iteration {it + 1}/{iters}: loss {loss:.5f} ({time.time() - t0:.1f} s)")
    with torch.no_grad():
        p = params()
    kw = {k: round(float(getattr(p, k)), 4) for k in FIT_NAMES}
    w = [round(float(x), 4) for x in p.steer_response[:-1]]
    kw["steer_response"] = tuple(w) + (round(1.0 - sum(w), 4),)  # rounded, still summing to 1
    fitted = dataclasses.replace(init, **kw)
    fitted.validate()
    return fitted


def errors(data: dict[str, np.ndarray], params: BicycleParams, horizon: int = 10) -> dict[str, Any]:
    """Prediction errors of ``params`` on usable trials: one-step (from the true state and the
    true steering history) and ``horizon``-step open loop from the trial start (straight, steady)."""
    keep = usable(data)
    A, S = data["actions"][keep], data["states"][keep]
    n, T = A.shape[:2]
    one_pos, one_th, one_v = [], [], []
    for k in range(T):
        pred = rollout_np(S[:, k], A[:, k:k + 1], params, prev_steer=A[:, :k, 1] if k else None)[:, 0]
        one_pos.append(np.linalg.norm(pred[:, :2] - S[:, k + 1, :2], axis=-1))
        one_th.append(np.abs(pred[:, 2] - S[:, k + 1, 2]))
        one_v.append(np.abs(pred[:, 3] - S[:, k + 1, 3]))
    pred = rollout_np(S[:, 0], A[:, :horizon], params)
    pos = np.linalg.norm(pred[..., :2] - S[:, 1:horizon + 1, :2], axis=-1)
    v0 = S[:, 0, 3]
    bands = {}
    for lo, hi in ((0, 5), (5, 10), (10, 15), (15, 22.5)):
        m = (v0 >= lo) & (v0 < hi)
        if m.any():
            bands[f"v0_{lo}-{hi}"] = {"n": int(m.sum()), "final_m": float(pos[m, -1].mean())}
    return {
        "n_trials": int(len(keep)), "n_used": int(n), "share_excluded": float(1 - keep.mean()),
        "one_step": {"pos_m": float(np.mean(one_pos)), "pos_p95_m": float(np.quantile(np.concatenate(one_pos), 0.95)),
                     "heading_rad": float(np.mean(one_th)), "speed_m_s": float(np.mean(one_v))},
        f"{horizon}_step": {"ade_m": float(pos.mean()), "fde_m": float(pos[:, -1].mean()),
                            "fde_p90_m": float(np.quantile(pos[:, -1], 0.9)),
                            "heading_final_rad": float(np.abs(pred[:, -1, 2] - S[:, horizon, 2]).mean()),
                            "speed_final_m_s": float(np.abs(pred[:, -1, 3] - S[:, horizon, 3]).mean()),
                            "by_speed": bands},
    }
