"""Skill execution: T low-level actions as one decision (paper III-C.3, "Acting").

The vehicle executes the whole sequence without re-planning; the skill's reward is the sum of
the T rewards (undiscounted, as in the paper); execution stops early when the episode ends.
The wrapped env is the ordinary per-step scenario object, so per-step agents and skill agents
share it.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np


class SkillStep(NamedTuple):
    obs: np.ndarray  # observation after the last executed step, uint8 [5, 84, 84]
    reward: float  # sum of the per-step rewards actually received
    terminated: bool
    truncated: bool
    info: dict[str, Any]  # the last step's info, plus "skill_steps" and "skill_rewards"
    steps: int  # low-level steps actually taken (<= T)


def execute_skill(env: gym.Env, actions: np.ndarray) -> SkillStep:
    """Run ``actions`` [T, 2] through ``env.step`` until done or exhausted."""
    actions = np.asarray(actions, dtype=np.float64)
    if actions.ndim != 2 or actions.shape[1] != 2:
        raise ValueError(f"a skill is an action sequence of shape [T, 2], got {actions.shape}")
    total = 0.0
    rewards = []
    obs, terminated, truncated, info = None, False, False, {}
    for a in actions:
        obs, r, terminated, truncated, info = env.step(a)
        total += r
        rewards.append(r)
        if terminated or truncated:
            break
    info = dict(info)
    info["skill_steps"] = len(rewards)
    info["skill_rewards"] = rewards
    return SkillStep(obs, total, bool(terminated), bool(truncated), info, len(rewards))


class SkillEnv(gym.Wrapper):
    """The scenario with one action = a ``[T, 2]`` sequence of ``[throttle, steer]``."""

    def __init__(self, env: gym.Env, horizon: int = 10):
        super().__init__(env)
        self.horizon = horizon
        self.action_space = gym.spaces.Box(-1.0, 1.0, (horizon, 2), dtype=np.float32)

    def step(self, actions):
        s = execute_skill(self.env, actions)
        return s.obs, s.reward, s.terminated, s.truncated, s.info
