"""Kinematic bicycle model of MetaDrive's default vehicle, in numpy and in torch.

One model, two array back-ends: :func:`rollout_np` (vectorised data generation) and
:func:`rollout_torch` (differentiable; used inside the skill decoder). Both map an initial
state ``[x, y, theta, v]`` ``[..., 4]`` and actions ``[throttle, steer]`` ``[..., T, 2]`` to the
states after each action ``[..., T, 4]``.

Units and conventions (HighwayEnv ``vehicle/kinematics.py`` style):

* ``x, y`` [m]: position of the chassis centre (MetaDrive's ``vehicle.position``), ``theta``
  [rad]: heading, counter-clockwise from +x, ``v`` [m/s]: speed (>= 0, no reverse gear).
* ``throttle`` in [-1, 1]: > 0 drives the engine, < 0 brakes, exactly 0 coasts;
  ``steer`` in [-1, 1]: +1 is the full left lock ``max_steer`` [rad]. Inputs are clipped.
* One step is ``dt`` = 0.1 s (MetaDrive: 0.02 s physics step x 5 decision repeat).

The model per step ``k`` (all parameters in :class:`BicycleParams`):

* Longitudinal, as MetaDrive's drivetrain behaves (engine force constant in speed, cut above
  ``v_max``; Bullet's brake/rolling friction):
  ``a = accel_gain * throttle``           for throttle > 0 and ``v <= v_max``,
  ``a = -coast_decel``                    for throttle == 0, or throttle > 0 and ``v > v_max``,
  ``a = -min(brake_gain u, brake_limit + brake_limit_slope u)``, ``u = -throttle``, for throttle < 0,
  minus a steering drag ``turn_drag * v * delta^2`` [m/s^2] (``delta``: effective steering angle). The speed stops at 0 (the
  step's distance is integrated exactly, including stopping inside the step).
* Lateral: MetaDrive's chassis answers the steering with a short lag (tyre slip, yaw
  inertia). The effective steering is a causal FIR filter of the commanded steering,
  ``delta_k = max_steer * sum_j steer_response[j] * steer_{k-j}`` (commands before the sequence
  are ``prev_steer``, default 0 = the vehicle was driving straight). Path curvature of the
  chassis centre is ``kappa = cos(beta) tan(delta) / wheelbase`` with the kinematic slip angle
  ``sin(beta) = cg_to_rear * kappa``, softly limited to the lateral acceleration
  ``max_lat_accel`` (``kappa / sqrt(1 + (kappa v^2 / max_lat_accel)^2)``).
* Each step moves along a circular arc of curvature ``kappa`` over the exact distance of the
  speed profile, so straight lines, circles and braking to a stop are integrated exactly.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class BicycleParams:
    """Parameters of the kinematic bicycle (defaults: fitted to MetaDrive 0.4.3's default vehicle
    by ``emts skills calibrate``; see docs/skills.md)."""

    dt: float = 0.1                 # s, one env step
    wheelbase: float = 2.469        # m, front-to-rear axle (MetaDrive: 1.052 + 1.417)
    cg_to_rear: float = 1.0891       # m, reference point (chassis centre) to rear axle
    max_steer: float = 0.6972       # rad, steering angle at steer = +-1 (MetaDrive: 40 deg)
    steer_response: tuple[float, ...] = (0.1938, 0.4852, 0.1879, 0.1331)  # FIR weights on steer_k, steer_{k-1}, ...
    max_lat_accel: float = 12.9264      # m/s^2, soft limit of v^2 * kappa (tyre friction)
    accel_gain: float = 2.7511       # m/s^2 at throttle = 1 (4 x 800 N / 1100 kg)
    coast_decel: float = 0.3982      # m/s^2 at throttle = 0 (Bullet rolling friction, brake 2.0)
    brake_gain: float = 24.4188        # m/s^2 per unit of brake (|throttle|), before saturation
    brake_limit: float = 4.8257        # m/s^2, tyre-limited braking: min(brake_gain u, brake_limit + brake_limit_slope u)
    brake_limit_slope: float = 9.144  # m/s^2 per unit of brake above the knee
    turn_drag: float = 0.0012          # 1/(s rad^2), steering drag: extra deceleration turn_drag * v * delta^2
    v_max: float = 22.222           # m/s, engine cut-off (MetaDrive: 80 km/h)

    def validate(self) -> None:
        from emts.errors import UserError

        if not self.dt > 0 or not self.wheelbase > 0 or not 0 <= self.cg_to_rear <= self.wheelbase:
            raise UserError(f"invalid bicycle geometry: dt={self.dt}, wheelbase={self.wheelbase}, cg_to_rear={self.cg_to_rear}")
        if not 0 < self.max_steer < math.pi / 2:
            raise UserError(f"bicycle max_steer must be in (0, pi/2) rad, got {self.max_steer}")
        if len(self.steer_response) < 1 or abs(sum(self.steer_response) - 1.0) > 1e-3:
            raise UserError(f"bicycle steer_response weights must sum to 1, got {self.steer_response}")
        for name in ("max_lat_accel", "accel_gain", "brake_gain", "brake_limit", "v_max"):
            if not getattr(self, name) > 0:
                raise UserError(f"bicycle {name} must be > 0, got {getattr(self, name)}")
        if self.coast_decel < 0 or self.turn_drag < 0 or self.brake_limit_slope < 0:
            raise UserError("bicycle coast_decel, brake_limit_slope and turn_drag must be >= 0")

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["steer_response"] = list(self.steer_response)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "BicycleParams":
        from emts.errors import UserError

        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise UserError(f"unknown bicycle parameter(s) {sorted(unknown)} (valid: {sorted(names)})")
        kw = dict(d)
        if "steer_response" in kw:
            kw["steer_response"] = tuple(float(w) for w in kw["steer_response"])
        p = cls(**kw)
        p.validate()
        return p


DEFAULT_PARAMS = BicycleParams()


# --------------------------------------------------------------------------------------------
# Array back-ends: the model is written once against this small namespace.
class _NP:
    lib = np

    @staticmethod
    def where(c, a, b):
        return np.where(c, a, b)

    @staticmethod
    def clip(a, lo, hi):
        return np.clip(a, lo, hi)

    @staticmethod
    def stack(xs, axis):
        return np.stack(xs, axis=axis)

    @staticmethod
    def concat(xs, axis):
        return np.concatenate(xs, axis=axis)

    @staticmethod
    def sinc_unnorm(a):  # sin(a) / a
        return np.sinc(a / np.pi)

    @staticmethod
    def full_like(a, v):
        return np.full_like(a, v)

    sqrt, sin, cos, tan, arcsin, abs = np.sqrt, np.sin, np.cos, np.tan, np.arcsin, np.abs


class _TorchNS:
    def __init__(self):
        import torch

        self.lib = torch
        self.sqrt, self.sin, self.cos, self.tan = torch.sqrt, torch.sin, torch.cos, torch.tan
        self.arcsin, self.abs = torch.asin, torch.abs

    def where(self, c, a, b):
        return self.lib.where(c, a, b)

    def clip(self, a, lo, hi):
        return self.lib.clamp(a, lo, hi)

    def stack(self, xs, axis):
        return self.lib.stack(xs, dim=axis)

    def concat(self, xs, axis):
        return self.lib.cat(xs, dim=axis)

    def sinc_unnorm(self, a):
        return self.lib.sinc(a / math.pi)

    def full_like(self, a, v):
        return self.lib.full_like(a, v)


def longitudinal_accel(xp, throttle, v, p: BicycleParams):
    """Commanded acceleration [m/s^2] (before cornering drag) for throttle in [-1, 1]."""
    # (parameters may be tensors while fitting, hence 0 * v - c instead of full_like)
    coast = 0.0 * v - p.coast_decel
    drive = xp.where(v <= p.v_max, p.accel_gain * throttle, coast)
    u = xp.clip(-throttle, 0.0, None)
    b_lin = p.brake_gain * u
    b_sat = p.brake_limit + p.brake_limit_slope * u
    brake = -xp.where(b_lin > b_sat, b_sat, b_lin)
    return xp.where(throttle > 0, drive, xp.where(throttle < 0, brake, coast))


def effective_steer(xp, steer, p: BicycleParams, prev_steer=None):
    """FIR-filtered steering command ``[..., T]`` (commands before the sequence: ``prev_steer``)."""
    taps = p.steer_response
    n = len(taps)
    if n == 1:
        return steer * taps[0]
    T = steer.shape[-1]
    if prev_steer is None:
        hist = [0.0 * steer[..., :1]] * (n - 1)
    elif prev_steer.ndim == steer.ndim - 1:  # one earlier command, held
        hist = [prev_steer[..., None] + 0.0 * steer[..., :1]] * (n - 1)
    else:  # [..., H] earlier commands, most recent last
        H = prev_steer.shape[-1]
        idx = [max(H - (n - 1 - i), 0) for i in range(n - 1)]  # time -(n-1)+i; older than known: oldest known
        hist = [prev_steer[..., j: j + 1] for j in idx]
    padded = xp.concat(hist + [steer], axis=-1)  # [..., n-1+T]
    out = 0.0
    for j, w in enumerate(taps):
        if w != 0.0:
            out = out + w * padded[..., n - 1 - j: n - 1 - j + T]
    return out


def _rollout(xp, state0, actions, p: BicycleParams, prev_steer=None):
    x, y, th, v = (state0[..., i] for i in range(4))
    throttle = xp.clip(actions[..., 0], -1.0, 1.0)
    steer = effective_steer(xp, xp.clip(actions[..., 1], -1.0, 1.0), p, prev_steer)
    delta = steer * p.max_steer
    tan_d = xp.tan(delta)
    dt = p.dt
    out = []
    for k in range(actions.shape[-2]):
        # Geometric curvature of the chassis-centre path (kinematic slip angle beta):
        # sin(beta) = lr * kappa, kappa = cos(beta) tan(delta) / L  =>  kappa = tan / sqrt(L^2 + lr^2 tan^2).
        kappa_geo = tan_d[..., k] / xp.sqrt(p.wheelbase ** 2 + (p.cg_to_rear * tan_d[..., k]) ** 2)
        # Speed profile over the step (using the start speed for the friction limit and drag).
        v2 = v * v
        kappa = kappa_geo / xp.sqrt(1.0 + (kappa_geo * v2 / p.max_lat_accel) ** 2)
        a = longitudinal_accel(xp, throttle[..., k], v, p) - p.turn_drag * v * delta[..., k] ** 2
        v_next = xp.clip(v + a * dt, 0.0, None)
        # Time moving inside the step: dt, or until the speed reaches zero.
        neg = a < 0
        t_move = xp.where(neg, xp.clip(v / xp.where(neg, -a, xp.full_like(a, 1.0)), 0.0, dt), xp.full_like(a, dt))
        dist = 0.5 * (v + v_next) * t_move
        dth = kappa * dist
        beta = xp.arcsin(xp.clip(p.cg_to_rear * kappa, -1.0, 1.0))
        chord = dist * xp.sinc_unnorm(0.5 * dth)
        heading = th + 0.5 * dth + beta
        x = x + chord * xp.cos(heading)
        y = y + chord * xp.sin(heading)
        th = th + dth
        v = v_next
        out.append(xp.stack([x, y, th, v], axis=-1))
    return xp.stack(out, axis=-2)


def rollout_np(state0, actions, params: BicycleParams = DEFAULT_PARAMS, prev_steer=None) -> np.ndarray:
    """States after each action.

    Args:
        state0: ``[..., 4]`` initial ``[x m, y m, theta rad, v m/s]``.
        actions: ``[..., T, 2]`` ``[throttle, steer]`` in [-1, 1] (clipped).
        params: model parameters.
        prev_steer: steering commands before the sequence, ``[...]`` (one, held) or ``[..., H]``
            (most recent last); default 0 (driving straight).
    Returns:
        ``[..., T, 4]`` float64 states ``x_1..x_T``.
    """
    state0 = np.asarray(state0, dtype=np.float64)
    actions = np.asarray(actions, dtype=np.float64)
    if state0.shape[-1] != 4 or actions.shape[-1] != 2 or actions.ndim < 2:
        raise ValueError(f"expected state0 [..., 4] and actions [..., T, 2], got {state0.shape} and {actions.shape}")
    state0 = np.broadcast_to(state0, actions.shape[:-2] + (4,))
    if prev_steer is not None:
        prev_steer = np.asarray(prev_steer, dtype=np.float64)
    return _rollout(_NP, state0, actions, params, prev_steer)


_TORCH_NS = None


def rollout_torch(state0, actions, params: BicycleParams = DEFAULT_PARAMS, prev_steer=None):
    """Differentiable torch version of :func:`rollout_np` (same shapes; dtype of ``actions``)."""
    global _TORCH_NS
    if _TORCH_NS is None:
        _TORCH_NS = _TorchNS()
    if state0.shape[-1] != 4 or actions.shape[-1] != 2 or actions.dim() < 2:
        raise ValueError(f"expected state0 [..., 4] and actions [..., T, 2], got {tuple(state0.shape)} and {tuple(actions.shape)}")
    state0 = state0.to(actions.dtype).expand(*actions.shape[:-2], 4)
    if prev_steer is not None:
        prev_steer = prev_steer.to(actions.dtype)
    return _rollout(_TORCH_NS, state0, actions, params, prev_steer)


def initial_state(v0):
    """``[..., 4]`` state at the origin, heading 0, speed ``v0`` [m/s] (numpy array or torch tensor)."""
    if hasattr(v0, "new_zeros"):  # torch
        import torch

        z = v0.new_zeros(v0.shape)
        return torch.stack([z, z, z, v0], dim=-1)
    v0 = np.asarray(v0, dtype=np.float64)
    z = np.zeros_like(v0)
    return np.stack([z, z, z, v0], axis=-1)
