"""``emts bench env``: emts env vs bare MetaDrive with the same observation, side by side.

Both run in this process one after the other (MetaDrive allows one engine per process), in
alternating rounds so machine drift hits both; engine start-up is excluded. The action is a
fixed half throttle; an episode that ends is reset with the next seed, and resets count in
the time of both. Bare MetaDrive runs MetaDrive's own functions; the emts env runs twice, with
:mod:`emts.envs.metadrive_speedups` (as it always drives) and without (``speedups_over_stock``).
"""

from __future__ import annotations

import time
from functools import partial

import numpy as np

from emts.envs.config import EnvConfig


def _set_speedups(on: bool) -> None:
    from emts.envs import metadrive_speedups

    metadrive_speedups.install() if on else metadrive_speedups.uninstall()


def _rate_bare(cfg: EnvConfig, steps: int, seed: int) -> float:
    from emts.envs.offline import prepare_metadrive
    from emts.envs.scenarios import metadrive_config, metadrive_env_class

    prepare_metadrive()
    from metadrive.envs.top_down_env import TopDownMetaDrive

    # the paper protocol's maps and traffic need emts's managers; strict runs stock MetaDrive
    cls = metadrive_env_class(cfg) if cfg.spec.traffic.emts_manager else TopDownMetaDrive
    env = cls(metadrive_config(cfg))
    try:
        _set_speedups(False)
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
        _set_speedups(True)


def _rate_emts(cfg: EnvConfig, steps: int, seed: int, speedups: bool = True) -> tuple[float, float, float]:
    """Steps/s of the emts env, the share of its step time spent inside MetaDrive's step
    (measured in the same run, so it is immune to machine drift), and steps per CPU second of
    this process (MetaDrive runs in it: a rate that other jobs on the cores disturb far less)."""
    from emts.envs.scenarios import make_env

    env = make_env(cfg.scenario, config=cfg)
    try:
        s = cfg.eval_seed_start + seed
        env.reset(seed=s)  # builds MetaDrive, which installs the speedups
        _set_speedups(speedups)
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
        t0, c0 = time.perf_counter(), time.process_time()
        in_step = 0.0
        for _ in range(steps):
            t = time.perf_counter()
            _, _, term, trunc, _ = env.step(a)
            in_step += time.perf_counter() - t
            if term or trunc:
                s += 1
                env.reset(seed=s)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        return steps / wall, inner[0] / in_step, steps / cpu
    finally:
        env.close()
        _set_speedups(True)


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
    bare, ours, inner, stock, ours_cpu, stock_cpu = [], [], [], [], [], []
    for _ in range(rounds):
        bare.append(_rate_bare(cfg, steps, seed))
        rate, share, cpu = _rate_emts(cfg, steps, seed)
        ours.append(rate)
        inner.append(share)
        ours_cpu.append(cpu)
        rate, _, cpu = _rate_emts(cfg, steps, seed, speedups=False)
        stock.append(rate)
        stock_cpu.append(cpu)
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
        # The emts env without emts.envs.metadrive_speedups (MetaDrive's own traffic code)
        "emts_env_stock_metadrive_steps_per_s": float(np.median(stock)),
        "speedups_over_stock": float(np.median(np.array(ours) / np.array(stock))),
        "emts_env_steps_per_cpu_s": float(np.median(ours_cpu)),
        "emts_env_stock_metadrive_steps_per_cpu_s": float(np.median(stock_cpu)),
        "speedups_over_stock_cpu": float(np.median(np.array(ours_cpu) / np.array(stock_cpu))),
    }
    if workers > 1:
        one = _rate_vector(cfg, steps, 1, seed, horizon)
        many = _rate_vector(cfg, steps * workers, workers, seed, horizon)
        out.update({"workers": workers, "skill_horizon": horizon, "vector_1_worker_steps_per_s": one,
                    f"vector_{workers}_workers_steps_per_s": many, "vector_scaling": many / one})
    return out
