"""``emts bench plan``, ``emts bench selfplay``, ``emts bench eval`` and ``emts bench train``.

* plan: one planning decision with the real network (random weights, or ``--checkpoint``):
  initial inference, experts and root composition, ``S`` simulations of K children, action
  choice and skill decoding, at batch ``B``. Median milliseconds per decision over
  ``--repeats`` decisions after a warm-up (the best of ``--rounds`` such medians, so other
  processes on a shared machine inflate it less), and root-simulations per second (``B * S / t``).
* eval: env steps per second of the trainer's greedy evaluation (``evaluate_greedy``) of one
  network, each ``(workers, groups)`` setting in turn over the same seeds, repeated ``--rounds``
  times so that machine drift hits every setting alike; the ratios to the first setting.
* selfplay: env steps per second of self-play collection (search + env workers + replay
  writes, no learning) next to bare MetaDrive (``TopDownMetaDrive`` stepped in a loop with a
  constant action) in the same number of worker processes, and their ratio. Engine start-up
  is excluded from both.
"""

from __future__ import annotations

import os
import time
from functools import partial

import numpy as np


def bench_plan(cfg, batch: int, repeats: int = 50, warmup: int = 5, checkpoint: str | None = None,
               rounds: int = 3) -> dict:
    import torch

    from emts.training import build
    from emts.training.actor import ActParams, Actor, search_settings

    from emts.utils.torchsetup import setup_torch
    setup_torch(cfg.threads)
    parts = build.build_parts(cfg)
    net = build.new_network(cfg, parts, cfg.seed)
    if checkpoint:
        from emts.training.agent import load_trained_agent

        net = load_trained_agent(checkpoint).actor.net
    settings = search_settings(cfg, parts.adapter)
    actor = Actor(net.eval(), parts.adapter, settings, seed=cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    obs = rng.integers(0, 256, size=(batch, *build.obs_shape(cfg)), dtype=np.uint8)
    speeds = rng.uniform(0.0, 10.0, size=batch)
    progress = rng.uniform(0.0, 1.0, size=(batch, 2)).astype(np.float32)
    params = ActParams(root=build.root_params(cfg, 0), temperature=1.0, noise=cfg.search.exploration_fraction > 0)
    from emts.observation import batched

    obs = batched(obs, speeds, progress)
    for _ in range(warmup):
        actor.plan(obs, params)
    # best of `rounds` medians: robust to other processes on a shared machine (as networks.bench)
    best, times = float("inf"), []
    for _ in range(rounds):
        ts = []
        for _ in range(repeats):
            t = time.perf_counter()
            actor.plan(obs, params)
            ts.append(time.perf_counter() - t)
        if np.median(ts) < best:
            best, times = float(np.median(ts)), ts
    med = best
    from emts.networks.muzero import count_parameters
    from emts.training.components import component_name

    return {"bench": "plan", "algo": cfg.algo, "batch": batch, "simulations": settings.num_simulations,
            "samples": settings.num_samples, "root_selection": settings.root_selection, "repeats": repeats,
            "rounds": rounds, "median_ms": 1e3 * med,
            "p10_ms": 1e3 * float(np.percentile(times, 10)), "p90_ms": 1e3 * float(np.percentile(times, 90)),
            "root_simulations_per_second": batch * settings.num_simulations / med,
            "decisions_per_second": batch / med, "network_parameters": count_parameters(net),
            "torch_threads": torch.get_num_threads(), "load_average_1min": _load(),
            "decoder": component_name(parts.decoder) if parts.decoder is not None else None,
            "experts": component_name(parts.experts) if parts.experts is not None else None}


# -- self-play vs bare MetaDrive -------------------------------------------------------------------


def _bare_env(env_cfg):
    from emts.envs.offline import prepare_metadrive
    from emts.envs.scenarios import metadrive_config

    prepare_metadrive()
    from metadrive.envs.top_down_env import TopDownMetaDrive

    env = TopDownMetaDrive(metadrive_config(env_cfg))
    env.reset(seed=env_cfg.eval_seed_start)
    return env


def _bare_steps(env, steps: int, seed: int) -> float:
    """Step a bare MetaDrive ``steps`` times (constant half throttle); returns elapsed seconds."""
    t0 = time.perf_counter()
    s = seed
    for _ in range(steps):
        _, _, term, trunc, _ = env.step([0.0, 0.5])
        if term or trunc:
            s += 1
            env.reset(seed=s)
    return time.perf_counter() - t0


class _BareSegments:
    """N bare-MetaDrive worker processes; ``rate(steps_per_worker)`` times one parallel segment."""

    def __init__(self, env_cfg, workers: int):
        from emts.envs.vector import ProcessVectorEnv

        self.env_cfg, self.workers = env_cfg, workers
        self.venv = ProcessVectorEnv(partial(_bare_env, env_cfg), workers)
        self.round = 0

    def rate(self, steps_per_worker: int) -> float:
        self.round += 1
        seeds = [self.env_cfg.eval_seed_start + 100 * i + 10 * self.round for i in range(self.workers)]
        t0 = time.perf_counter()
        res = self.venv.call(_bare_steps, [(steps_per_worker, s) for s in seeds])
        wall = time.perf_counter() - t0
        if not all(ok for ok, _ in res):
            raise RuntimeError(f"bare MetaDrive worker failed: {res}")
        return self.workers * steps_per_worker / wall

    def close(self) -> None:
        self.venv.close()


class _SelfPlaySegments:
    """Self-play collection (no learning) over N env workers; ``rate(steps)`` times one segment."""

    def __init__(self, cfg):
        from emts.training import build
        from emts.training.actor import ActParams, Actor, search_settings
        from emts.training.replay import ReplayBuffer
        from emts.training.selfplay import Collector
        from emts.utils.torchsetup import setup_torch

        setup_torch(cfg.threads)
        parts = build.build_parts(cfg)
        net = build.new_network(cfg, parts, cfg.seed).eval()
        settings = search_settings(cfg, parts.adapter)
        actor = Actor(net, parts.adapter, settings, seed=cfg.seed)
        spec = build.replay_spec(cfg, parts, settings.num_samples)
        self.replay = ReplayBuffer(spec, 20_000)
        seed_rng = np.random.default_rng(cfg.seed)
        limit = build.train_seed_limit(cfg)
        self.pool = build.make_pool(cfg, cfg.selfplay.workers)
        self.col = Collector(self.pool, actor, spec, cfg.selfplay.groups, lambda: int(seed_rng.integers(0, limit)),
                             lambda traj, stats: self.replay.add(traj), cfg.targets.timeout_is_terminal)
        self.params = ActParams(root=build.root_params(cfg, 0), temperature=1.0,
                                noise=cfg.search.exploration_fraction > 0)
        self.col.start(self.params)
        for g in range(len(self.col.groups)):  # warm-up round (numba, first decisions)
            self.col.step_group(g, self.params)
        self.decisions = 0

    def rate(self, steps: int) -> float:
        done = 0
        t0 = time.perf_counter()
        while done < steps:
            for g in range(len(self.col.groups)):
                rs = self.col.step_group(g, self.params)
                done += rs.env_steps
                self.decisions += rs.decisions
        return done / (time.perf_counter() - t0)

    def close(self) -> None:
        self.col.close()
        self.pool.close()


def bench_selfplay(cfg, steps: int, rounds: int = 3) -> dict:
    """Alternating segments of ``steps`` env steps (bare, self-play, bare, ...) so machine drift hits both."""
    from emts.training.build import env_config

    workers = cfg.selfplay.workers
    load0 = _load()
    sp = _SelfPlaySegments(cfg)
    bare = _BareSegments(env_config(cfg), workers)
    try:
        bare.rate(20)  # warm-up
        sp_rates, bare_rates = [], []
        for _ in range(rounds):
            bare_rates.append(bare.rate(max(1, steps // workers)))
            sp_rates.append(sp.rate(steps))
    finally:
        sp.close()
        bare.close()
    ratios = [a / b for a, b in zip(sp_rates, bare_rates)]
    return {"bench": "selfplay", "algo": cfg.algo, "scenario": cfg.scenario, "workers": workers,
            "groups": cfg.selfplay.groups, "simulations": cfg.search.num_simulations, "samples": cfg.search.num_samples,
            "steps_per_segment": steps, "rounds": rounds,
            "selfplay_env_steps_per_s": float(np.median(sp_rates)), "bare_metadrive_steps_per_s": float(np.median(bare_rates)),
            "ratio": float(np.median(ratios)), "ratios": [round(r, 3) for r in ratios],
            "load_average_1min": [load0, _load()], "cpus": os.cpu_count()}


def bench_eval(cfg, settings: list[tuple[int, int]], episodes: int, rounds: int = 2,
               checkpoint: str | None = None) -> dict:
    """Greedy evaluation throughput of one network at each ``(workers, groups)`` in ``settings``."""
    from emts.training import build
    from emts.training.actor import ActParams, Actor, search_settings
    from emts.training.evaluator import evaluate_greedy
    from emts.utils.torchsetup import setup_torch

    setup_torch(cfg.threads)
    parts = build.build_parts(cfg)
    net = build.new_network(cfg, parts, cfg.seed)
    if checkpoint:
        from emts.training.agent import load_trained_agent

        net = load_trained_agent(checkpoint).actor.net
    seeds = build.eval_seeds(cfg)[:episodes]
    params = ActParams(root=build.root_params(cfg, 0))
    load0 = _load()
    pools = {w: build.make_pool(cfg, w) for w in sorted({w for w, _ in settings})}
    rates: dict[tuple[int, int], list[float]] = {s: [] for s in settings}
    summaries = {}
    try:
        from emts import observation

        warm = Actor(net.eval(), parts.adapter, search_settings(cfg, parts.adapter), seed=cfg.seed)
        for pool in pools.values():  # untimed: every worker's engine start-up, numba, the first decisions
            obs, infos = pool.reset([seeds[0]] * pool.num_envs, list(range(pool.num_envs)))
            warm.plan(observation.stack([observation.from_env(o, i) for o, i in zip(obs, infos)]), params)
        for _ in range(rounds):
            for w, g in settings:
                actor = Actor(net.eval(), parts.adapter, search_settings(cfg, parts.adapter), seed=cfg.seed)
                eps: list = []
                t0 = time.perf_counter()
                summaries[(w, g)] = evaluate_greedy(pools[w], actor, seeds, params, eps, groups=g)
                rates[(w, g)].append(sum(int(e["steps"]) for e in eps) / (time.perf_counter() - t0))
    finally:
        for pool in pools.values():
            pool.close()
    base = float(np.median(rates[settings[0]]))
    rows = [{"workers": w, "groups": g, "env_steps_per_s": float(np.median(rates[(w, g)])),
             "rates": [round(r, 2) for r in rates[(w, g)]], "ratio": float(np.median(rates[(w, g)])) / base,
             "completion_rate": summaries[(w, g)]["completion_rate"]} for w, g in settings]
    return {"bench": "eval", "algo": cfg.algo, "scenario": cfg.scenario, "protocol": cfg.env.protocol,
            "episodes": len(seeds), "rounds": rounds, "simulations": cfg.search.num_simulations,
            "samples": search_settings(cfg, parts.adapter).num_samples, "checkpoint": checkpoint, "settings": rows,
            "load_average_1min": [load0, _load()], "cpus": os.cpu_count()}


def _load() -> float:
    """1-minute load average: on a shared machine, other processes' load shapes both rates."""
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:
        return float("nan")


# -- the whole training loop -------------------------------------------------------------------------


def bench_train(cfg, steps: int) -> dict:
    """``emts bench train``: real training (self-play + learner at the configured replay ratio) on
    ``cfg``'s backend. The replay is first filled to the warm-up (``learner.min_replay_decisions``,
    untimed); then ``steps`` env steps are timed. CPU seconds come from the processes' own clocks:
    simulation from the env steps (``info["sim_cpu_s"]``), planning from the self-play processes,
    learning from the learner's process; ``parallel_efficiency = (CPU seconds / cores) / wall``."""
    import tempfile
    from pathlib import Path

    from emts.config import replace
    from emts.training.trainer import Trainer

    never = 10**12
    cfg = replace(cfg, env_steps=never, eval=replace(cfg.eval, at_start=False, every_env_steps=never),
                  checkpoint=replace(cfg.checkpoint, every_env_steps=never, every_minutes=1e9),
                  log=replace(cfg.log, progress=False, tensorboard=False, export_curve=""))
    lc = cfg.learner
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    load0 = _load()
    with tempfile.TemporaryDirectory(prefix="emts-bench-train-") as tmp:
        tr = Trainer.create(cfg, Path(tmp) / "run")
        try:
            tr._start_session()
            c = tr.counters
            t_warm = time.perf_counter()
            tr.train_until(lambda: tr.replay.num_decisions >= lc.min_replay_decisions)
            warmup_s = time.perf_counter() - t_warm
            s0, d0, u0 = c.env_steps, c.decisions, c.learner_steps
            tr.cpu = {k: 0.0 for k in tr.cpu}
            tr.lag.row()
            t0 = time.perf_counter()
            tr.train_until(lambda: c.env_steps >= s0 + steps)  # it ends with the segment's owed updates done
            wall = time.perf_counter() - t0
            lag = tr.lag.row()
            seg_steps, seg_decisions, done = c.env_steps - s0, c.decisions - d0, c.learner_steps - u0
            restarts = c.actor_restarts
        finally:
            tr.close()
    cpu = {k: round(v, 2) for k, v in tr.cpu.items()}
    total = sum(tr.cpu.values())
    return {"bench": "train", "backend": cfg.backend, "algo": cfg.algo, "scenario": cfg.scenario,
            "actors": cfg.ray.actors if cfg.backend == "ray" else (cfg.selfplay.actors if cfg.backend == "process" else 0),
            "workers_per_actor": cfg.selfplay.workers, "groups": cfg.selfplay.groups,
            "simulations": cfg.search.num_simulations, "steps": seg_steps, "decisions": seg_decisions,
            "warmup_decisions": lc.min_replay_decisions, "warmup_s": round(warmup_s, 1), "wall_s": round(wall, 2),
            "env_steps_per_s": seg_steps / wall,
            "learner_updates": {"done": done, "configured": lc.replay_ratio * seg_decisions / lc.batch_size},
            "cpu_s": cpu, "cpu_s_total": round(total, 2), "cores": cores,
            "parallel_efficiency": total / cores / wall, "policy_lag_mean": lag["policy_lag"],
            "policy_lag_max": lag["policy_lag_max"], "actor_restarts": restarts,
            "load_average_1min": [load0, _load()]}
