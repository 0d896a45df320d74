"""Functions run inside env worker processes (kept free of torch so workers stay light)."""

from __future__ import annotations

import time

import numpy as np

from emts.envs.skill import execute_skill


def step_autoreset(env, actions, next_seed: int | None):
    """Execute one decision (skill [T, 2] or action [2]); if the episode ends, reset with ``next_seed``
    (None: leave it ended).

    Returns ``(obs, reward, terminated, truncated, info)``; a finished episode's info carries
    ``reset_obs`` and ``reset_info`` of the next one, so the reset costs the worker's time, not
    the planner's.
    """
    cpu0 = time.process_time()  # this worker's CPU in the simulator (emts bench train)
    a = np.asarray(actions)
    if a.ndim == 2:
        s = execute_skill(env, a)
        obs, r, term, trunc, info = s.obs, s.reward, s.terminated, s.truncated, s.info
    else:
        obs, r, term, trunc, info = env.step(a)
        info = dict(info, skill_steps=1)
    if (term or trunc) and next_seed is not None:
        info = dict(info)
        info["reset_obs"], info["reset_info"] = env.reset(seed=int(next_seed))
        info.pop("skill_rewards", None)
    info = dict(info, sim_cpu_s=time.process_time() - cpu0)
    return obs, r, term, trunc, info
