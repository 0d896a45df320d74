"""Tiny stand-in envs with the scenario API, for fast tests of plumbing (never of driving)."""

from __future__ import annotations

import os
import time

import gymnasium as gym
import numpy as np

from emts.envs.scenarios import OBS_SHAPE


class CountingEnv(gym.Env):
    """Observation pixels hold the step count; reward 1 per step; ends after ``length`` steps."""

    def __init__(self, length: int = 50):
        self.length = length
        self.observation_space = gym.spaces.Box(0, 255, OBS_SHAPE, dtype=np.uint8)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        self.t = 0
        self.seed_used = 0

    def _obs(self):
        return np.full(OBS_SHAPE, self.t % 256, np.uint8)

    def reset(self, *, seed=None, options=None):
        self.t, self.seed_used = 0, int(seed or 0)
        return self._obs(), {"seed": self.seed_used, "pid": os.getpid()}

    def step(self, action):
        self.t += 1
        done = self.t >= self.length
        info = {"pid": os.getpid(), "success": done, "crash": False, "out_of_road": False, "timeout": False,
                "route_completion": self.t / self.length, "speed_kmh": 0.0, "task": "straight"}
        return self._obs(), 1.0, done, False, info


def crash_worker(env, code: int = 1):
    """For tests: kill the worker process from inside."""
    os._exit(code)


def hang_worker(env, seconds: float = 60.0):
    """For tests: hang the worker."""
    time.sleep(seconds)


def worker_pid(env):
    return os.getpid()
