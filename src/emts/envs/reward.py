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


# -- the paper protocol: the authors' terms (REFERENCE.md §2b) ---------------------------------------
# The authors reward one decision (a 1 s skill); emts steps at 0.1 s and a skill's reward is the sum
# of its steps' rewards. So the per-decision amounts (heading, jerk, slow speed) are paid a tenth
# per step, the broken-line penalty once at the decision's last step, and the terminal value
# *replaces* the decision: the ending step pays ``terminal - (this decision's earlier rewards)``,
# so a skill that ends the episode sums to exactly the terminal value.


class PaperStepState(NamedTuple):
    progress_m: float  # metres along the route this step
    lateral_offset_m: float  # from the centre of the ego's lane
    lane_width_m: float
    heading_error_rad: float  # ego heading minus the lane's, wrapped to [-pi, pi]
    jerk: float  # |change of acceleration| / 0.1 s, m/s^3
    speed_mps: float
    on_broken_line: bool  # only counted at a decision's last step
    decisions_left: int  # whole decisions before the time limit


class PaperRewardTerms(NamedTuple):
    driving: float  # driving_per_m * progress * lateral factor
    speed: float  # slow-speed penalty (+ the roundabout's speed bonus)
    jerk: float
    termination: float  # on the last step: terminal value - everything else this decision
    heading: float
    broken_line: float


def paper_terminal_value(spec, outcome: Outcome, decisions_left: int) -> float | None:
    """The decision's reward when the episode ends in it (``spec``: a PaperRewardSpec), else None."""
    if outcome.success:
        return spec.success + spec.success_per_decision_left * max(0, decisions_left)
    if outcome.crash:
        return spec.crash
    if outcome.out_of_road:
        return spec.out_of_road
    if outcome.timeout:
        return spec.timeout
    return None


def paper_step_terms(spec, avg_speed_mps: float, decision_steps: int, s: PaperStepState, outcome: Outcome,
                     decision_return_so_far: float) -> PaperRewardTerms:
    """One 0.1 s step's terms; their sum is the step's reward."""
    lateral = float(np.clip(1.0 - spec.lateral_weight * abs(s.lateral_offset_m) / s.lane_width_m, 0.0, 1.0))
    driving = spec.driving_per_m * s.progress_m * lateral
    heading = -spec.heading_per_rad * abs(s.heading_error_rad) / decision_steps
    jerk = -spec.jerk_weight * max(float(np.tanh((s.jerk - spec.jerk_threshold) / spec.jerk_scale)), 0.0) / decision_steps
    slow = -spec.slow_penalty if s.speed_mps < avg_speed_mps - spec.slow_margin_mps else 0.0
    speed = (slow + spec.speed_bonus_per_mps * s.speed_mps) / decision_steps
    broken = spec.broken_line if s.on_broken_line else 0.0
    dense = driving + heading + jerk + speed + broken
    terminal = paper_terminal_value(spec, outcome, s.decisions_left)
    termination = 0.0 if terminal is None else terminal - decision_return_so_far - dense
    return PaperRewardTerms(driving, speed, jerk, termination, heading, broken)
