"""Task-agnostic, ego-centric motion-primitive library (TaEc), T-step windows.

``build_library(cfg)`` enumerates primitive families on grids (shape parameters x speed
profiles x initial speeds), turns each into a reference in the start frame (initial pose at
the origin, heading 0), finds the ``[throttle, steer]`` sequence that makes the calibrated
bicycle model (:mod:`emts.motion.bicycle`) track it (batched projected Adam through
:func:`~emts.motion.bicycle.rollout_torch`, from an analytic feed-forward guess), and keeps the
states the model produces from those actions. Actions and states are therefore consistent by
construction: ``states == rollout_np(initial_state(v0), actions)``.

Families (``FAMILIES``):

* ``constant``: constant controls (throttle grid x steering grid scaled to a lateral
  acceleration envelope at v0).
* ``accelerate``, ``cruise``, ``brake``, ``stop``: straight speed profiles (constant, ramp-in,
  ramp-out accelerations; braking to a standstill inside the window; standing still).
* ``lane_change_left/right``: quintic lateral profile in road-aligned coordinates, widths
  3.0-4.0 m, durations 2-5 s, cut into T-step windows at 0.5 s phases (start, middle, end).
* ``probe_left/right``: go out 0.5-1.5 m and come back (``64 (tau (1 - tau))^3`` bump),
  1.5-3 s, windows at 0.5 s phases.
* ``turn_left/right``: constant-curvature arcs and clothoid entries/exits (radius 8-200 m).
* ``uturn``: tight arcs near full lock (radius 3.3-6.7 m) at low speed.
* ``lattice``: cubic Bezier paths to a lattice of end offsets (0.1-2 m, at most 0.3 x the
  path length) and end headings (up to 0.3 rad).

Path families are crossed with speed profiles (constant, +1, -1, -3 m/s^2). Candidates whose
reference exceeds the drivable envelope (curvature, lateral acceleration), that the model
cannot track (mean error > ``max_track_error``) or that leave the friction circle
(``friction_limit`` while cornering; MetaDrive's car spins beyond it) are dropped and counted.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from emts.config import param
from emts.errors import UserError
from emts.motion.bicycle import DEFAULT_PARAMS, BicycleParams, initial_state, rollout_np

FAMILIES = ("constant", "accelerate", "cruise", "brake", "stop", "lane_change_left", "lane_change_right",
            "probe_left", "probe_right", "turn_left", "turn_right", "uturn", "lattice")
FAMILY_INDEX = {name: i for i, name in enumerate(FAMILIES)}
LIBRARY_FORMAT = "emts-motion-library-v1"


@dataclass(frozen=True)
class LibraryConfig:
    T: int = param(10, "steps per trajectory (0.1 s each)", low=2, high=50)
    v0_max: float = param(23.0, "largest initial speed [m/s] (MetaDrive's engine cuts off at 22.2)", low=1.0, high=40.0)
    density: float = param(1.0, "multiplies the number of initial speeds drawn per family grid", low=0.05, high=20.0)
    max_lat_accel: float = param(6.0, "lateral acceleration envelope of the references [m/s^2]", low=0.5, high=12.0)
    friction_limit: float = param(8.0, "drop trajectories whose combined acceleration exceeds this [m/s^2]", low=1.0, high=20.0)
    max_track_error: float = param(0.35, "drop references the model cannot follow (mean position error) [m]", low=0.01, high=10.0)
    solver_iters: int = param(150, "Adam iterations of the tracking solver", low=0, high=5000)
    solver_lr: float = param(0.05, "Adam step size of the tracking solver", low=1e-4, high=1.0)
    seed: int = param(0, "seed of the initial-speed draws", low=0)


# --------------------------------------------------------------------------------------------
# Reference construction (numpy). A reference is a fine time grid over the window
# (``SUB`` points per step) with road-frame x, y and speed; it is moved to the start frame.
SUB = 10
SPEED_PROFILES = ((0.0, "const"), (1.0, "const"), (-1.0, "const"), (-3.0, "const"))


def _v0_draws(rng: np.random.Generator, n: int, lo: float, hi: float) -> np.ndarray:
    """Stratified initial speeds in [lo, hi]: one uniform draw in each of n equal bins."""
    n = max(1, int(round(n)))
    return lo + (hi - lo) * (np.arange(n) + rng.random(n)) / n


def _accel_profile(a: np.ndarray, shape: np.ndarray, t: np.ndarray, tw: float) -> np.ndarray:
    """[N, M] acceleration: shape 0 constant, 1 ramp-in (0 -> a), 2 ramp-out (a -> 0)."""
    frac = t[None, :] / tw
    w = np.where(shape[:, None] == 0, 1.0, np.where(shape[:, None] == 1, frac, 1.0 - frac))
    return a[:, None] * w


def _integrate_speed(v0: np.ndarray, acc: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Speed (clipped at 0) and distance on the fine grid (trapezoid)."""
    h = np.diff(t)
    v = np.empty_like(acc)
    v[:, 0] = v0
    for m in range(1, acc.shape[1]):
        v[:, m] = np.maximum(v[:, m - 1] + 0.5 * (acc[:, m - 1] + acc[:, m]) * h[m - 1], 0.0)
    s = np.concatenate([np.zeros((len(v0), 1)), np.cumsum(0.5 * (v[:, 1:] + v[:, :-1]) * h, axis=1)], axis=1)
    return v, s


def _path_from_curvature(kappa: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Integrate heading/position along arc length s [N, M] with curvature kappa [N, M]."""
    ds = np.diff(s, axis=1)
    th = np.concatenate([np.zeros((len(s), 1)), np.cumsum(0.5 * (kappa[:, 1:] + kappa[:, :-1]) * ds, axis=1)], axis=1)
    thm = 0.5 * (th[:, 1:] + th[:, :-1])
    x = np.concatenate([np.zeros((len(s), 1)), np.cumsum(np.cos(thm) * ds, axis=1)], axis=1)
    y = np.concatenate([np.zeros((len(s), 1)), np.cumsum(np.sin(thm) * ds, axis=1)], axis=1)
    return x, y, th


@dataclass
class _Refs:
    family: np.ndarray   # [N] int
    x: np.ndarray        # [N, M] start frame
    y: np.ndarray
    v: np.ndarray        # [N, M] path speed
    steer0: np.ndarray | None = None  # [N, T] steering guess (constant family: the actual controls)
    throttle: np.ndarray | None = None  # [N, T] exact throttle (action-defined families)
    exact: bool = False  # action-defined: no tracking, states are just the rollout

    def __len__(self) -> int:
        return len(self.family)


def _to_start_frame(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Translate/rotate fine-grid paths so that the first point is the origin, heading 0."""
    # Heading at t=0 from a second-order one-sided difference.
    dx0 = -1.5 * x[:, 0] + 2 * x[:, 1] - 0.5 * x[:, 2]
    dy0 = -1.5 * y[:, 0] + 2 * y[:, 1] - 0.5 * y[:, 2]
    moving = np.hypot(dx0, dy0) > 1e-9
    th0 = np.where(moving, np.arctan2(dy0, dx0), 0.0)
    c, s = np.cos(-th0)[:, None], np.sin(-th0)[:, None]
    X, Y = x - x[:, :1], y - y[:, :1]
    return c * X - s * Y, s * X + c * Y


class _Builder:
    def __init__(self, cfg: LibraryConfig, params: BicycleParams):
        self.cfg, self.p = cfg, params
        self.T = cfg.T
        self.tw = cfg.T * params.dt
        self.t = np.linspace(0.0, self.tw, cfg.T * SUB + 1)
        self.rng = np.random.default_rng(cfg.seed)
        self.kappa_max = 0.9 * math.tan(params.max_steer) / math.hypot(params.wheelbase, params.cg_to_rear * math.tan(params.max_steer))

    def n(self, base: float) -> int:
        return max(1, int(round(base * self.cfg.density)))

    def envelope_steer(self, v0: np.ndarray) -> np.ndarray:
        """Steering command whose curvature gives max_lat_accel at v0 (capped at full lock)."""
        p = self.p
        kappa = np.minimum(self.cfg.max_lat_accel / np.maximum(v0, 1e-3) ** 2, self.kappa_max / 0.9)
        delta = np.arctan(kappa * p.wheelbase / np.sqrt(np.maximum(1 - (p.cg_to_rear * kappa) ** 2, 1e-6)))
        return np.minimum(delta / p.max_steer, 1.0)

    # -- action-defined families -------------------------------------------------------
    def constant(self) -> _Refs:
        thr = np.array([-1.0, -0.5, -0.2, -0.05, 0.0, 0.05, 0.2, 0.5, 1.0])
        frac = np.array([-1.0, -0.5, -0.2, -0.05, 0.0, 0.05, 0.2, 0.5, 1.0])
        v0 = _v0_draws(self.rng, self.n(45), 0.0, self.cfg.v0_max)
        V, TH, FR = np.meshgrid(v0, thr, frac, indexing="ij")
        V, TH, FR = V.ravel(), TH.ravel(), FR.ravel()
        st = FR * self.envelope_steer(V)
        return self._exact(FAMILY_INDEX["constant"], V, np.repeat(TH[:, None], self.T, 1), np.repeat(st[:, None], self.T, 1))

    def longitudinal(self) -> list[_Refs]:
        """accelerate / cruise / brake / stop: straight, throttle from the exact inverse map."""
        out = []
        T, dt = self.T, self.p.dt
        tk = (np.arange(T) + 0.5) * dt  # mid-step times
        specs = []
        # accelerate: constant, ramp-in, ramp-out accelerations
        for a in (0.5, 1.0, 1.5, 2.0, 2.5):
            for shape in (0, 1, 2):
                specs.append(("accelerate", a, shape, 0.0, self.p.v_max - 0.3, 130))
        for a in (-0.3, -0.15, 0.0, 0.15, 0.3):
            specs.append(("cruise", a, 0, 0.5, self.cfg.v0_max, 400))
        for a in (-0.5, -1.0, -2.0, -3.0, -4.5, -6.0, -8.0):
            for shape in (0, 1, 2):
                specs.append(("brake", a, shape, 1.0, self.cfg.v0_max, 130))
        for fam, a, shape, lo, hi, n in specs:
            v0 = _v0_draws(self.rng, self.n(n), lo, hi)
            acc = np.full((len(v0), T), a) * np.where(shape == 0, 1.0, np.where(shape == 1, tk / self.tw, 1 - tk / self.tw))[None]
            out.append(self._from_accel(FAMILY_INDEX[fam], v0, acc))
        # stop: brake to a standstill at t_stop inside the window; standing still
        for frac_stop in (0.3, 0.5, 0.7, 0.9, 1.0):
            v0 = _v0_draws(self.rng, self.n(400), 0.3, 8.0)
            a = -np.minimum(v0 / (frac_stop * self.tw), 7.5)
            out.append(self._from_accel(FAMILY_INDEX["stop"], v0, np.repeat(a[:, None], T, 1)))
        for thr in (-1.0, -0.3, 0.0):
            v0 = np.zeros(self.n(30))
            out.append(self._exact(FAMILY_INDEX["stop"], v0, np.full((len(v0), T), thr), np.zeros((len(v0), T))))
        return out

    def _from_accel(self, fam: int, v0: np.ndarray, acc: np.ndarray) -> _Refs:
        """Straight motion with desired per-step accelerations; throttle by the exact inverse."""
        T = self.T
        thr = np.zeros((len(v0), T))
        v = v0.copy()
        for k in range(T):
            thr[:, k] = throttle_for_accel(acc[:, k], v, self.p)
            s = rollout_np(initial_state(v), np.stack([thr[:, k:k + 1], np.zeros((len(v), 1))], -1), self.p)
            v = s[:, 0, 3]
        return self._exact(fam, v0, thr, np.zeros_like(thr))

    def _exact(self, fam: int, v0: np.ndarray, thr: np.ndarray, steer: np.ndarray) -> _Refs:
        n = len(v0)
        z = np.zeros((n, 1))
        return _Refs(family=np.full(n, fam), x=z, y=z, v=v0[:, None], steer0=steer, throttle=thr, exact=True)

    # -- path families -------------------------------------------------------------------
    def _speed(self, v0: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        acc = np.repeat(a[:, None], len(self.t), 1)
        return _integrate_speed(v0, acc, self.t)

    def lateral_profile(self, kind: str) -> _Refs:
        """Lane changes and probes: road-aligned x = s(t) (speed profile), lateral y(t)."""
        rows = []
        if kind == "lane_change":
            for W in (3.0, 3.5, 4.0):
                for D in (2.0, 3.0, 4.0, 5.0):
                    for ph in np.arange(0.0, D - self.tw + 1e-9, 0.5):
                        rows.append((W, D, ph))
            n_v0 = 15
        else:
            for W in (0.5, 1.0, 1.5):
                for D in (1.5, 2.0, 3.0):
                    for ph in np.arange(0.0, D - 0.5 + 1e-9, 0.5):
                        rows.append((W, D, ph))
            n_v0 = 30
        out = []
        for sign, fam in ((1.0, f"{kind}_left"), (-1.0, f"{kind}_right")):
            for a, _ in SPEED_PROFILES:
                v0 = _v0_draws(self.rng, self.n(n_v0), 3.0, self.cfg.v0_max)
                G = np.array(rows)
                V = np.repeat(v0, len(G))
                W, D, PH = (np.tile(G[:, i], len(v0)) for i in range(3))
                vx, sx = self._speed(V, np.full(len(V), a))
                tau = np.clip((PH[:, None] + self.t[None]) / D[:, None], 0.0, 1.0)
                if kind == "lane_change":
                    prof = 10 * tau ** 3 - 15 * tau ** 4 + 6 * tau ** 5
                    dprof = (30 * tau ** 2 - 60 * tau ** 3 + 30 * tau ** 4) / D[:, None]
                else:
                    prof = 64 * (tau * (1 - tau)) ** 3
                    dprof = 192 * (tau * (1 - tau)) ** 2 * (1 - 2 * tau) / D[:, None]
                y = sign * W[:, None] * prof
                vy = sign * W[:, None] * dprof
                vpath = np.hypot(vx, vy)
                X, Y = _to_start_frame(sx, y)
                out.append(_Refs(family=np.full(len(V), FAMILY_INDEX[fam]), x=X, y=Y, v=vpath))
        return out

    def arcs(self) -> list[_Refs]:
        out = []
        specs = []
        for k in (0.005, 0.01, 0.02, 0.035, 0.05, 0.08, 0.12):
            for shape in (0, 1, 2):
                specs.append(("turn", k, shape, 1.0, self.cfg.v0_max, 40))
        for k in (0.15, 0.2, 0.25, 0.3):
            for shape in (0, 1):
                specs.append(("uturn", k, shape, 0.5, 7.0, 40))
        for fam, kap, shape, lo, hi, n in specs:
            for sign in (1.0, -1.0):
                name = fam if fam == "uturn" else ("turn_left" if sign > 0 else "turn_right")
                for a, _ in SPEED_PROFILES[:3] if fam == "uturn" else SPEED_PROFILES:
                    v0 = _v0_draws(self.rng, self.n(n), lo, min(hi, math.sqrt(self.cfg.max_lat_accel / kap) + 1.0))
                    v, s = self._speed(v0, np.full(len(v0), a))
                    frac = self.t[None] / self.tw
                    w = 1.0 if shape == 0 else (frac if shape == 1 else 1.0 - frac)
                    kappa = sign * kap * np.broadcast_to(w, s.shape)
                    x, y, _ = _path_from_curvature(kappa, s)
                    out.append(_Refs(family=np.full(len(v0), FAMILY_INDEX[name]), x=x, y=y, v=v))
        return out

    def lattice(self) -> list[_Refs]:
        out = []
        ye_grid = np.array([-2.0, -1.2, -0.6, -0.3, -0.1, 0.1, 0.3, 0.6, 1.2, 2.0])  # m, capped at 0.3 L
        the = np.array([-0.3, -0.15, -0.05, 0.0, 0.05, 0.15, 0.3])
        u = np.linspace(0.0, 1.0, 201)
        for a, _ in SPEED_PROFILES:
            v0 = _v0_draws(self.rng, self.n(30), 1.0, self.cfg.v0_max)
            V, YE, TE = (g.ravel() for g in np.meshgrid(v0, ye_grid, the, indexing="ij"))
            v, s = self._speed(V, np.full(len(V), a))
            L = s[:, -1]
            ye = np.clip(YE, -0.3 * L, 0.3 * L)
            xe = np.sqrt(np.maximum(L ** 2 - ye ** 2, 0.0))
            d = L / 3.0
            P = np.stack([np.zeros_like(L), np.zeros_like(L), d, np.zeros_like(L),
                          xe - d * np.cos(TE), ye - d * np.sin(TE), xe, ye], -1).reshape(-1, 4, 2)
            b = np.stack([(1 - u) ** 3, 3 * u * (1 - u) ** 2, 3 * u ** 2 * (1 - u), u ** 3], -1)  # [U, 4]
            curve = np.einsum("uj,njc->nuc", b, P)  # [N, U, 2]
            seg = np.linalg.norm(np.diff(curve, axis=1), axis=-1)
            arc = np.concatenate([np.zeros((len(V), 1)), np.cumsum(seg, axis=1)], axis=1)
            x = np.empty_like(s)
            y = np.empty_like(s)
            stretch = arc[:, -1] / np.maximum(L, 1e-9)  # the curve is a bit longer than the chord L
            for i in range(len(V)):
                x[i] = np.interp(s[i] * stretch[i], arc[i], curve[i, :, 0])
                y[i] = np.interp(s[i] * stretch[i], arc[i], curve[i, :, 1])
            v = v * stretch[:, None]
            out.append(_Refs(family=np.full(len(V), FAMILY_INDEX["lattice"]), x=x, y=y, v=v))
        return out


def throttle_for_accel(a, v, p: BicycleParams = DEFAULT_PARAMS) -> np.ndarray:
    """Invert the longitudinal model: throttle in [-1, 1] giving acceleration ``a`` at speed ``v``
    (saturating where ``a`` is out of reach; 0 acceleration maps to a vanishing positive throttle)."""
    a = np.asarray(a, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    drive = np.clip(a / p.accel_gain, 1e-4, 1.0)
    u_lin = -a / p.brake_gain
    knee = p.brake_limit / max(p.brake_gain - p.brake_limit_slope, 1e-9)
    u = np.where(u_lin <= knee, u_lin, (-a - p.brake_limit) / max(p.brake_limit_slope, 1e-9))
    return np.where(a >= 0, drive, -np.clip(u, 0.0, 1.0))


# --------------------------------------------------------------------------------------------
def _reference_ok(r: _Refs, b: _Builder) -> np.ndarray:
    """Envelope check of path references: curvature below the steering limit, lateral
    acceleration within ``max_lat_accel`` (+ 20 %)."""
    dx, dy = np.gradient(r.x, axis=1), np.gradient(r.y, axis=1)
    ddx, ddy = np.gradient(dx, axis=1), np.gradient(dy, axis=1)
    sp2 = dx ** 2 + dy ** 2
    kappa = np.abs(dx * ddy - dy * ddx) / np.maximum(sp2, 1e-12) ** 1.5
    kappa = np.where(sp2 > 1e-10, kappa, 0.0)
    lat = kappa * r.v ** 2
    return (kappa.max(1) <= b.kappa_max) & (lat.max(1) <= 1.2 * b.cfg.max_lat_accel)


def _targets(r: _Refs, T: int) -> tuple[np.ndarray, np.ndarray]:
    idx = np.arange(1, T + 1) * SUB
    x, y, v = r.x[:, idx], r.y[:, idx], r.v[:, idx]
    # heading from the tangent at the sample
    dx = np.gradient(r.x, axis=1)[:, idx]
    dy = np.gradient(r.y, axis=1)[:, idx]
    th = np.unwrap(np.arctan2(dy, dx), axis=1)
    th = np.where(np.hypot(dx, dy) > 1e-9, th, 0.0)
    return np.stack([x, y, th, v], -1), r.v[:, 0]


def _guess(r: _Refs, targets: np.ndarray, v0: np.ndarray, p: BicycleParams) -> np.ndarray:
    """Feed-forward actions: exact throttle inverse for the speed profile; steering from the
    reference curvature per step, one step early for the steering lag."""
    T = targets.shape[1]
    vprev = np.concatenate([v0[:, None], targets[:, :-1, 3]], 1)
    acc = (targets[:, :, 3] - vprev) / p.dt
    thr = throttle_for_accel(acc, vprev, p)
    th = np.concatenate([np.zeros((len(v0), 1)), targets[:, :, 2]], 1)
    dist = np.maximum(0.5 * (vprev + targets[:, :, 3]) * p.dt, 1e-6)
    kappa = np.diff(th, axis=1) / dist
    delta = np.arctan(kappa * p.wheelbase)
    steer = np.clip(delta / p.max_steer, -1, 1)
    steer = np.concatenate([steer[:, 1:], steer[:, -1:]], 1)
    return np.stack([thr, steer], -1)


def solve_tracking(state_targets: np.ndarray, v0: np.ndarray, init_actions: np.ndarray, p: BicycleParams,
                   iters: int = 150, lr: float = 0.05, batch: int = 8192) -> np.ndarray:
    """Actions ``[N, T, 2]`` that make the model follow ``state_targets`` ``[N, T, 4]``.

    Per-trajectory loss: position error^2 [m^2] + (3 m/rad * heading error)^2 +
    0.5 (speed error [m/s])^2 + 0.02 * sum of squared action changes; projected Adam keeps the
    actions in [-1, 1]."""
    import torch

    out = np.empty_like(init_actions, dtype=np.float32)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # small ops: threads only contend (and the machine is shared)
    try:
        _solve_batches(out, state_targets, v0, init_actions, p, iters, lr, batch)
    finally:
        torch.set_num_threads(threads)
    return out


def _solve_batches(out, state_targets, v0, init_actions, p, iters, lr, batch):
    import torch

    from emts.motion.bicycle import rollout_torch

    for lo in range(0, len(v0), batch):
        sl = slice(lo, lo + batch)
        tgt = torch.tensor(state_targets[sl], dtype=torch.float32)
        s0 = torch.tensor(initial_state(v0[sl]), dtype=torch.float32)
        act = torch.tensor(init_actions[sl], dtype=torch.float32).clamp(-1, 1).requires_grad_(True)
        opt = torch.optim.Adam([act], lr=lr)
        for _ in range(iters):
            opt.zero_grad()
            st = rollout_torch(s0, act, p)
            e = st - tgt
            loss = (e[..., 0] ** 2 + e[..., 1] ** 2 + 9.0 * e[..., 2] ** 2 + 0.5 * e[..., 3] ** 2).sum(-1)
            prev = torch.cat([torch.zeros_like(act[:, :1, 1:]), act[:, :-1, 1:]], 1)
            smooth = ((act[:, 1:, 0] - act[:, :-1, 0]) ** 2).sum(-1) + ((act[:, :, 1:] - prev) ** 2).sum((-1, -2))
            (loss + 0.02 * smooth).sum().backward()
            opt.step()
            with torch.no_grad():
                act.clamp_(-1.0, 1.0)
        out[sl] = act.detach().numpy()


@dataclass
class Library:
    """Arrays of a built library (float32): ``actions [N,T,2]``, ``states [N,T,4]`` (start
    frame; state ``t`` is after action ``t``), ``v0 [N]`` m/s, ``family [N]`` (index into
    ``family_names``)."""

    actions: np.ndarray
    states: np.ndarray
    v0: np.ndarray
    family: np.ndarray
    family_names: tuple[str, ...]
    params: BicycleParams
    meta: dict[str, Any]

    def __len__(self) -> int:
        return len(self.v0)

    @property
    def T(self) -> int:
        return int(self.actions.shape[1])

    def counts(self) -> dict[str, int]:
        return {name: int((self.family == i).sum()) for i, name in enumerate(self.family_names)}

    def subset(self, idx) -> "Library":
        return Library(self.actions[idx], self.states[idx], self.v0[idx], self.family[idx], self.family_names, self.params, self.meta)

    def split(self, test_share: float = 0.1, seed: int = 0) -> tuple["Library", "Library"]:
        """Deterministic random split (train, test)."""
        rng = np.random.default_rng(seed)
        perm = rng.permutation(len(self))
        n_test = int(round(test_share * len(self)))
        return self.subset(np.sort(perm[n_test:])), self.subset(np.sort(perm[:n_test]))


def build_library(cfg: LibraryConfig = LibraryConfig(), params: BicycleParams = DEFAULT_PARAMS,
                  log: Callable[[str], None] | None = None) -> Library:
    t_start = time.time()
    b = _Builder(cfg, params)
    groups: list[_Refs] = [b.constant(), *b.longitudinal(), *b.lateral_profile("lane_change"),
                           *b.lateral_profile("probe"), *b.arcs(), *b.lattice()]
    exact = [g for g in groups if g.exact]
    paths = [g for g in groups if not g.exact]
    dropped = {name: {"envelope": 0, "tracking": 0, "friction": 0} for name in FAMILIES}

    acts, v0s, fams = [], [], []
    for g in exact:
        acts.append(np.stack([g.throttle, g.steer0], -1))
        v0s.append(g.v[:, 0])
        fams.append(g.family)
    # Path families: envelope filter, then the tracking solver on all of them at once.
    tg_all, v0_all, fam_all, guess_all = [], [], [], []
    for g in paths:
        ok = _reference_ok(g, b)
        for f in np.unique(g.family[~ok]):
            dropped[FAMILIES[f]]["envelope"] += int(((g.family == f) & ~ok).sum())
        g = _Refs(family=g.family[ok], x=g.x[ok], y=g.y[ok], v=g.v[ok])
        tg, v0 = _targets(g, cfg.T)
        tg_all.append(tg)
        v0_all.append(v0)
        fam_all.append(g.family)
        guess_all.append(_guess(g, tg, v0, params))
    tg, v0p, famp, guess = (np.concatenate(a) for a in (tg_all, v0_all, fam_all, guess_all))
    t_solve = time.time()
    if log:
        log(f"references: {len(famp)} path + {sum(len(g) for g in exact)} action-defined; solving tracking ...")
    sol = solve_tracking(tg, v0p, guess, params, iters=cfg.solver_iters, lr=cfg.solver_lr) if cfg.solver_iters else guess
    st = rollout_np(initial_state(v0p), sol, params)
    err = np.linalg.norm(st[..., :2] - tg[..., :2], axis=-1).mean(-1)
    good = err <= cfg.max_track_error
    for f in np.unique(famp[~good]):
        dropped[FAMILIES[f]]["tracking"] += int(((famp == f) & ~good).sum())
    acts.append(sol[good])
    v0s.append(v0p[good])
    fams.append(famp[good])
    solve_s = time.time() - t_solve

    actions = np.concatenate(acts).astype(np.float64)
    v0 = np.concatenate(v0s)
    family = np.concatenate(fams).astype(np.int16)
    states = rollout_np(initial_state(v0), actions, params)
    # Friction circle (MetaDrive's car slides or spins beyond it).
    vprev = np.concatenate([v0[:, None], states[:, :-1, 3]], 1)
    a_long = (states[:, :, 3] - vprev) / params.dt
    th = np.concatenate([np.zeros((len(v0), 1)), states[:, :, 2]], 1)
    a_lat = 0.5 * (vprev + states[:, :, 3]) * np.diff(th, axis=1) / params.dt
    # Straight-line braking is exempt: MetaDrive brakes up to ~14 m/s^2 without sliding.
    fric_ok = ~((np.hypot(a_long, a_lat) > cfg.friction_limit) & (np.abs(a_lat) > 1.0)).any(1)
    # Label speed profiles by outcome: a brake that reaches a standstill is a stop, and back.
    stopped = states[:, -1, 3] < 0.05
    family = np.where((family == FAMILY_INDEX["brake"]) & stopped, FAMILY_INDEX["stop"], family)
    family = np.where((family == FAMILY_INDEX["stop"]) & ~stopped, FAMILY_INDEX["brake"], family).astype(np.int16)
    for f in np.unique(family[~fric_ok]):
        dropped[FAMILIES[f]]["friction"] += int(((family == f) & ~fric_ok).sum())
    # Exact duplicates (e.g. standing still with different steering) are kept once.
    keep = fric_ok
    key = np.round(np.concatenate([actions.reshape(len(v0), -1), v0[:, None]], 1), 4)
    _, first = np.unique(key, axis=0, return_index=True)
    uniq = np.zeros(len(v0), bool)
    uniq[first] = True
    keep &= uniq
    lib = Library(actions=actions[keep].astype(np.float32), states=states[keep].astype(np.float32),
                  v0=v0[keep].astype(np.float32), family=family[keep], family_names=FAMILIES, params=params, meta={})
    lib.meta = {
        "format": LIBRARY_FORMAT, "config": _asdict(cfg), "bicycle": params.to_dict(),
        "counts": lib.counts(), "dropped": dropped, "n_duplicates": int((fric_ok & ~uniq).sum()),
        "tracking_error_m": {"mean": float(err[good].mean()), "p95": float(np.quantile(err[good], 0.95))},
        "build_seconds": round(time.time() - t_start, 2), "solve_seconds": round(solve_s, 2),
    }
    if log:
        log(f"library: {len(lib)} trajectories in {lib.meta['build_seconds']:.1f} s (solver {solve_s:.1f} s)")
    return lib


def _asdict(cfg) -> dict:
    import dataclasses

    return dataclasses.asdict(cfg)


def save_library(lib: Library, path: str | Path) -> Path:
    """Compressed npz, written atomically."""
    from emts.utils.io import atomic_path

    path = Path(path)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, actions=lib.actions, states=lib.states, v0=lib.v0, family=lib.family,
                                family_names=np.array(lib.family_names), meta=np.array(json.dumps(lib.meta)))
    return path


def load_library(path: str | Path) -> Library:
    path = Path(path)
    if not path.is_file():
        raise UserError(f"motion library not found: {path} (build one with `emts skills build --out {path}`)")
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            lib = Library(actions=z["actions"], states=z["states"], v0=z["v0"], family=z["family"],
                          family_names=tuple(str(s) for s in z["family_names"]),
                          params=BicycleParams.from_dict(meta["bicycle"]), meta=meta)
    except UserError:
        raise
    except Exception as exc:
        raise UserError(f"motion library {path} is corrupt or not an emts library ({type(exc).__name__}); rebuild it") from None
    if meta.get("format") != LIBRARY_FORMAT:
        raise UserError(f"motion library {path} has format {meta.get('format')!r}, expected {LIBRARY_FORMAT!r}; rebuild it")
    n, T = lib.actions.shape[:2]
    if lib.actions.shape != (n, T, 2) or lib.states.shape != (n, T, 4) or lib.v0.shape != (n,) or lib.family.shape != (n,):
        raise UserError(f"motion library {path} has inconsistent array shapes; rebuild it")
    return lib
