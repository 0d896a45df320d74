"""Latents of a few straight speed profiles, for root children the experts do not propose.

Why: in the shipped skill space the straight braking skills occupy a sliver at the edge of the
latent box (at 7 m/s, 0.08 % of the box decodes to a mean throttle below -0.3 with less than
0.05 of steer, all at ``z_0 > 0.96``), and braking is 2-4 % of the experts' demonstration
windows. So neither the experts' proposals nor the network's f ever offer the search a way to
brake, and the model never sees what braking leads to.

:class:`PrimitiveLatents` decodes a fixed random set of latents at every initial speed on a
grid and keeps, per speed and per target mean throttle, the latent whose skill comes closest
to "that throttle, no steer". ``latents(speeds)`` returns them for the nearest grid speed.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from emts.networks.distributions import ATANH_CLIP

from emts.search.emts_root import TARGET_THROTTLES  # noqa: F401 (hard brake, hold, brake, accelerate)
STEER_WEIGHT = 5.0  # cost per unit of max |steer| against per unit of throttle error


class PrimitiveLatents:
    """``latents(speeds [B]) -> [B, M, d]`` for the M = len(throttles) straight primitives."""

    def __init__(self, actions_fn: Callable[[np.ndarray, np.ndarray], np.ndarray], latent_dim: int,
                 max_speed: float = 23.0, speed_step: float = 1.0, candidates: int = 20_000, seed: int = 0,
                 throttles: tuple[float, ...] = TARGET_THROTTLES):
        """``actions_fn(z [n, d] float32, speeds [n]) -> actions [n, T, 2]`` (the skill decoder);
        ``throttles``: the target mean throttle of each primitive, in the order children are filled."""
        rng = np.random.default_rng(seed)
        z = rng.uniform(-ATANH_CLIP, ATANH_CLIP, (candidates, latent_dim)).astype(np.float32)
        self.speeds = np.arange(0.0, max_speed + 1e-9, speed_step)
        m = len(throttles)
        self.table = np.zeros((len(self.speeds), m, latent_dim), np.float32)  # [S, M, d]
        self.achieved = np.zeros((len(self.speeds), m, 2))  # [S, M, (mean throttle, max |steer|)]
        targets = np.asarray(throttles, dtype=np.float64)
        for i, v in enumerate(self.speeds):
            acts = np.asarray(actions_fn(z, np.full(candidates, v)))
            thr = acts[:, :, 0].mean(1)
            steer = np.abs(acts[:, :, 1]).max(1)
            cost = np.abs(thr[:, None] - targets[None]) + STEER_WEIGHT * steer[:, None]  # [n, M]
            best = cost.argmin(0)
            self.table[i] = z[best]
            self.achieved[i, :, 0], self.achieved[i, :, 1] = thr[best], steer[best]

    @property
    def num_primitives(self) -> int:
        return self.table.shape[1]

    def latents(self, speeds: np.ndarray) -> np.ndarray:
        v = np.asarray(speeds, dtype=np.float64).reshape(-1)
        row = np.clip(np.rint((v - self.speeds[0]) / (self.speeds[1] - self.speeds[0] if len(self.speeds) > 1 else 1.0)),
                      0, len(self.speeds) - 1).astype(np.int64)
        return self.table[row]
