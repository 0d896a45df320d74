"""The toy lane task: a fast built-in env where a good skill sequence is known.

A kinematic car (the stand-in decoder's bicycle: 3 m/s^2 per unit throttle, 0.5 rad per unit
steer, speed in [0, 10] m/s, dt 0.1 s) starts on a straight road at a random lateral offset,
heading and speed, and must reach ``x = goal_m`` within ``time_limit`` steps without leaving
the road (``|y| > half_width_m``). The known good skill sequence: full throttle and steer
back to the centre line (:func:`good_latent`); it finishes in about 5 skill decisions.

* observation: uint8 ``[1, 8, 8]``: horizontal bands holding the quantised lateral offset,
  heading, speed and progress (so the network is tiny and the experts can read the state);
* action: ``[throttle, steer]`` in [-1, 1], like the driving scenarios; info has the same keys
  (``success``, ``route_completion``, ``crash``, ``out_of_road``, ``timeout``, ``speed_mps``,
  ``speed_kmh``, ``task``);
* reward: progress / 4 per metre (10 over the route), +5 on success, -5 when leaving the road
  or timing out. The good policy earns about 15; a random policy about -4.

``ToyExperts`` implements the ExpertEnsemble interface: three noisy, differently tuned copies
of the good policy (cautious, normal, aggressive) with truncated-Gaussian densities.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import torch

from emts.training.components import BoxGaussianExperts
from emts.training.config import ToyConfig

OBS_SHAPE = (1, 8, 8)
DT, WHEELBASE, ACCEL, MAX_STEER, MAX_SPEED = 0.1, 2.5, 3.0, 0.5, 10.0
HEADING_RANGE = math.pi / 2
# network that fits the toy observation (an emts NetworkConfig override)
TOY_NETWORK = dict(obs_channels=1, obs_height=8, obs_width=8, hidden_channels=16, downsample_steps=1,
                   num_res_blocks=0, state_dim=64, hidden_dim=64)


def encode_state(y: float, theta: float, v: float, x: float, cfg: ToyConfig) -> np.ndarray:
    feats = np.array([(y / cfg.half_width_m + 1.0) / 2.0, (theta / HEADING_RANGE + 1.0) / 2.0,
                      v / MAX_SPEED, x / cfg.goal_m])
    q = np.round(np.clip(feats, 0.0, 1.0) * 255.0).astype(np.uint8)
    return np.repeat(np.repeat(q, 2)[:, None], 8, axis=1)[None]  # [1, 8, 8]


def decode_obs(obs: np.ndarray | torch.Tensor, cfg: ToyConfig) -> torch.Tensor:
    """obs [B, 1, 8, 8] -> state [B, 4] = (y, theta, v, x)."""
    o = torch.as_tensor(obs)[:, 0, ::2, 0].to(torch.float32) / 255.0  # [B, 4]
    return torch.stack([(o[:, 0] * 2 - 1) * cfg.half_width_m, (o[:, 1] * 2 - 1) * HEADING_RANGE,
                        o[:, 2] * MAX_SPEED, o[:, 3] * cfg.goal_m], dim=-1)


def good_latent(state: torch.Tensor, throttle: float = 1.0, gain: float = 1.0) -> torch.Tensor:
    """The known good skill for states [B, 4]: throttle, and a steer that turns back to the centre.

    Desired heading ``-atan(0.4 y)``; the steer closes the heading error in ~1 s.
    Latent in the stand-in decoder's layout ``(throttle, steer_0, steer_T)``.
    """
    y, th, v = state[:, 0], state[:, 1], state[:, 2].clamp_min(1.0)
    err = th + torch.atan(0.4 * gain * y)
    yaw_rate = -err / 0.8
    steer = (torch.atan(yaw_rate * WHEELBASE / v) / MAX_STEER).clamp(-1.0, 1.0)
    thr = torch.full_like(y, throttle)
    return torch.stack([thr, steer, 0.5 * steer], dim=-1).clamp(-0.999, 0.999)


class ToyLaneEnv(gym.Env):
    """See the module docstring."""

    def __init__(self, config: ToyConfig | None = None):
        self.cfg = config or ToyConfig()
        self.observation_space = gym.spaces.Box(0, 255, OBS_SHAPE, dtype=np.uint8)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        self.state = np.zeros(4)  # y, theta, v, x
        self.t = 0
        self.ret = 0.0
        self.seed_used = 0

    @property
    def speed_mps(self) -> float:
        return float(self.state[2])

    def progress_info(self) -> dict[str, float]:
        """``time_left`` (fraction of the time limit) and ``route_completion`` now, as in ``info``."""
        return {"time_left": max(0.0, 1.0 - self.t / self.cfg.time_limit),
                "route_completion": float(np.clip(self.state[3] / self.cfg.goal_m, 0.0, 1.0))}

    def _obs(self) -> np.ndarray:
        y, th, v, x = self.state
        return encode_state(y, th, v, x, self.cfg)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.seed_used = int(seed or 0)
        rng = np.random.default_rng(self.seed_used)
        hw = self.cfg.half_width_m
        self.state = np.array([rng.uniform(-0.5, 0.5) * hw, rng.uniform(-0.4, 0.4), rng.uniform(0.0, 3.0), 0.0])
        self.t, self.ret = 0, 0.0
        return self._obs(), {"seed": self.seed_used, "task": "lane", "speed_mps": self.speed_mps, **self.progress_info()}

    def step(self, action):
        thr, steer = np.clip(np.asarray(action, dtype=np.float64).reshape(2), -1.0, 1.0)
        y, th, v, x = self.state
        v = float(np.clip(v + thr * ACCEL * DT, 0.0, MAX_SPEED))
        th = th + v / WHEELBASE * math.tan(steer * MAX_STEER) * DT
        th = (th + math.pi) % (2 * math.pi) - math.pi
        x_new = x + v * math.cos(th) * DT
        y = y + v * math.sin(th) * DT
        self.state = np.array([y, th, v, x_new])
        self.t += 1
        success = x_new >= self.cfg.goal_m
        out_of_road = (not success) and abs(y) > self.cfg.half_width_m
        terminated = success or out_of_road
        timeout = (not terminated) and self.t >= self.cfg.time_limit
        r = (min(x_new, self.cfg.goal_m) - min(x, self.cfg.goal_m)) / 4.0
        r += 5.0 if success else (-5.0 if (out_of_road or timeout) else 0.0)
        self.ret += r
        info = {"success": bool(success), "crash": False, "out_of_road": bool(out_of_road), "timeout": bool(timeout),
                **self.progress_info(), "speed_mps": v,
                "speed_kmh": v * 3.6, "task": "lane", "return": self.ret, "steps": self.t, "seed": self.seed_used}
        return self._obs(), float(r), bool(terminated), bool(timeout), info


class ToyExperts(BoxGaussianExperts):
    """Three noisy copies of :func:`good_latent`: cautious (throttle 0.4), normal (0.7), aggressive (1.0).

    Each gets a fixed latent offset of size ``cfg.expert_noise`` (so none is perfect) and a
    truncated-Gaussian density of std 0.15 / 0.2 / 0.3.
    """

    name = "toy"

    def __init__(self, config: ToyConfig | None = None):
        super().__init__(std=(0.15, 0.2, 0.3), latent_dim=3)
        self.cfg = config or ToyConfig()
        n = self.cfg.expert_noise
        self._offset = torch.tensor([[0.0, n, n], [0.0, -n, 0.0], [0.0, 0.5 * n, -n]])
        self._throttle = (0.4, 0.7, 1.0)
        self._gain = (0.7, 1.0, 1.5)

    def latents(self, obs, speed=None) -> torch.Tensor:
        state = decode_obs(obs, self.cfg)
        out = [good_latent(state, self._throttle[i], self._gain[i]) + self._offset[i] for i in range(3)]
        return torch.stack(out, dim=1).clamp(-0.999, 0.999)  # [B, 3, 3]


def make_toy_env(config: ToyConfig | None = None) -> ToyLaneEnv:
    return ToyLaneEnv(config)


class CrashingToyEnv(ToyLaneEnv):
    """For tests of worker failures: the worker process dies at its ``crash_at``-th step, once
    (a marker file makes the restarted worker survive)."""

    def __init__(self, config: ToyConfig | None = None, crash_at: int = 5, marker: str = ""):
        super().__init__(config)
        self.crash_at, self.marker, self.count = crash_at, marker, 0

    def step(self, action):
        import os

        self.count += 1
        if self.count == self.crash_at and self.marker:
            try:  # O_EXCL: when two workers get here at once, exactly one dies
                os.close(os.open(self.marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
            except FileExistsError:
                return super().step(action)
            os._exit(3)
        return super().step(action)
