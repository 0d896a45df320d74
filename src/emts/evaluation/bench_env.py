"""``emts bench env``: emts env vs bare MetaDrive with the same observation, side by side.

Both run in this process one after the other (MetaDrive allows one engine per process), in
alternating rounds so machine drift hits both; engine start-up is excluded. The action is a
fixed half throttle; an episode that ends is reset with the next seed, and resets count in
the time of both.
"""

from __future__ import annotations

import time
from functools import partial

import numpy as np

from emts.envs.config import EnvConfig


def _rate_bare(cfg: EnvConfig, steps: int, seed: int) -> float:
    from emts.envs.offline import prepare_metadrive
    from emts.envs.scenarios import metadrive_config, metadrive_env_class

    prepare_metadrive()
    from metadrive.envs.top_down_env import TopDownMetaDrive

    # the paper protocol's maps and traffic need emts's managers; strict runs stock MetaDrive
    cls = metadrive_env_class(cfg) if cfg.spec.traffic.emts_manager else TopDownMetaDrive
    env = cls(metadrive_config(cfg))
    try:
        s = cfg.eval_seed_start + seed
        env.reset(seed=cfg.map_seed(s))
        t0 = time.perf_counter()
        for _ in range(steps):
            _, _, term, trunc, _ = env.step([0.0, 0.5])
            if term or trunc:
                s += 1
                env.reset(seed=cfg.map_seed(s))
        return steps / (time.perf_counter() - t0)
    finally:
        env.close()


def _rate_emts(cfg: EnvConfig, steps: int, seed: int) -> tuple[float, float]:
    """Steps/s of the emts env, and the share of its step time spent inside MetaDrive's step
    (measured in the same run, so it is immune to machine drift)."""
    from emts.envs.scenarios import make_env

    env = make_env(cfg.scenario, config=cfg)
    try:
        s = cfg.eval_seed_start + seed
        env.reset(seed=s)
        inner = [0.0]
        md_step = env.metadrive.step

        def timed_step(action):
            t = time.perf_counter()
            out = md_step(action)
            inner[0] += time.perf_counter() - t
            return out

        env.metadrive.step = timed_step
        a = np.array([0.5, 0.0])
        t0 = time.perf_counter()
        in_step = 0.0
        for _ in range(steps):
            t = time.perf_counter()
            _, _, term, trunc, _ = env.step(a)
            in_step += time.perf_counter() - t
            if term or trunc:
                s += 1
                env.reset(seed=s)
        return steps / (time.perf_counter() - t0), inner[0] / in_step
    finally:
        env.close()


def _rate_vector(cfg: EnvConfig, steps: int, workers: int, seed: int, horizon: int = 1) -> float:
    """Env steps/s through the worker interface; ``horizon`` > 1 sends [T, 2] skills."""
    from emts.envs.scenarios import make_env
    from emts.envs.vector import ProcessVectorEnv

    with ProcessVectorEnv(partial(make_env, cfg.scenario, cfg), workers) as venv:
        seeds = [cfg.eval_seed_start + seed + i for i in range(workers)]
        next_seed = seeds[-1] + 1
        venv.reset(seeds)
        actions = np.tile([0.5, 0.0], (workers, 1)) if horizon == 1 else np.tile([0.5, 0.0], (workers, horizon, 1))
        rounds = max(1, steps // (workers * horizon))
        taken = 0
        t0 = time.perf_counter()
        for _ in range(rounds):
            _, _, term, trunc, infos = venv.step(actions)
            taken += sum(i.get("skill_steps", 1) for i in infos)
            done = np.flatnonzero(term | trunc)
            if len(done):
                venv.reset(list(range(next_seed, next_seed + len(done))), done)
                next_seed += len(done)
        return taken / (time.perf_counter() - t0)


def bench_env(cfg: EnvConfig, steps: int, workers: int = 1, seed: int = 0, rounds: int = 2, horizon: int = 1) -> dict:
    bare, ours, inner = [], [], []
    for _ in range(rounds):
        bare.append(_rate_bare(cfg, steps, seed))
        rate, share = _rate_emts(cfg, steps, seed)
        ours.append(rate)
        inner.append(share)
    out = {
        "scenario": cfg.scenario,
        "protocol": cfg.protocol,
        "steps": steps,
        "rounds": rounds,
        "bare_metadrive_steps_per_s": float(np.median(bare)),
        "emts_env_steps_per_s": float(np.median(ours)),
        "emts_over_bare": float(np.median(ours) / np.median(bare)),
        # Same-run measure: MetaDrive's share of the emts step time; 1 - share is the wrapper.
        "wrapper_overhead_fraction": float(1.0 - np.median(inner)),
    }
    if workers > 1:
        one = _rate_vector(cfg, steps, 1, seed, horizon)
        many = _rate_vector(cfg, steps * workers, workers, seed, horizon)
        out.update({"workers": workers, "skill_horizon": horizon, "vector_1_worker_steps_per_s": one,
                    f"vector_{workers}_workers_steps_per_s": many, "vector_scaling": many / one})
    return out
