"""The paper's reward, r_t = c1 R_driving + c2 R_speed + c3 R_jerk + c4 R_termination.

Pure functions of plain numbers so each term can be checked on constructed cases.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from emts.envs.config import RewardConfig


class RewardTerms(NamedTuple):
    driving: float  # metres of progress along the route this step (negative when reversing)
    speed: float  # speed_kmh / max_speed_kmh, clipped to [0, 1]
    jerk: float  # -|a_t - a_{t-1}|^2 / 8, in [-1, 0] for actions in [-1, 1]^2
    termination: float  # sparse: success / crash / out_of_road / timeout value, else 0


class Outcome(NamedTuple):
    success: bool
    crash: bool
    out_of_road: bool
    timeout: bool


def termination_term(cfg: RewardConfig, outcome: Outcome) -> float:
    """Success wins over the failure flags (MetaDrive can report both on the last step)."""
    if outcome.success:
        return cfg.success
    if outcome.crash:
        return cfg.crash
    if outcome.out_of_road:
        return cfg.out_of_road
    if outcome.timeout:
        return cfg.timeout
    return 0.0


def reward_terms(cfg: RewardConfig, progress_m: float, speed_kmh: float, action: np.ndarray,
                 prev_action: np.ndarray, outcome: Outcome) -> RewardTerms:
    da = np.asarray(action, dtype=np.float64) - np.asarray(prev_action, dtype=np.float64)
    return RewardTerms(
        driving=float(progress_m),
        speed=float(np.clip(speed_kmh / cfg.max_speed_kmh, 0.0, 1.0)),
        jerk=-float(da @ da) / 8.0,
        termination=termination_term(cfg, outcome),
    )


def total_reward(cfg: RewardConfig, terms: RewardTerms) -> float:
    return cfg.c1 * terms.driving + cfg.c2 * terms.speed + cfg.c3 * terms.jerk + cfg.c4 * terms.termination
