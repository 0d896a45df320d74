"""Evaluate a policy on held-out seeds of one scenario."""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from emts.envs.config import EnvConfig
from emts.envs.skill import execute_skill
from emts.episode import STOPPED_KMH, EpisodeResult, EpisodeTally  # noqa: F401 (also imported from here)


def run_episode(env, agent, seed: int, on_decision=None) -> EpisodeResult:
    """One episode; the agent returns an action [2] or a skill [T, 2] each decision.

    ``on_decision(env, action)``, if given, is called before each action is executed (emts trace)."""
    obs, info = env.reset(seed=seed)
    agent.reset(env, seed)
    tally = EpisodeTally.start(seed, info)
    while True:
        a = np.asarray(agent.act(obs, env))
        tally.decide()
        if on_decision is not None:
            on_decision(env, a)
        if a.ndim == 2:
            s = execute_skill(env, a)
            obs, r, term, trunc, info, n = s.obs, s.reward, s.terminated, s.truncated, s.info, s.steps
        else:
            obs, r, term, trunc, info = env.step(a)
            n = 1
        tally.add(r, info, n)
        if term or trunc:
            return tally.result(info)


_WORKER_AGENTS: dict[tuple, Any] = {}


def _episode_in_worker(env, policy_spec: str, seed: int, agent_overrides: tuple[str, ...] = ()) -> EpisodeResult:
    from emts.evaluation.agents import make_agent

    key = (policy_spec, tuple(agent_overrides))
    agent = _WORKER_AGENTS.get(key)
    if agent is None:
        agent = _WORKER_AGENTS[key] = make_agent(policy_spec, tuple(agent_overrides))
    return run_episode(env, agent, seed)


def eval_seeds(cfg: EnvConfig, episodes: int, seed: int) -> list[int]:
    """Held-out seeds: ``eval_seed_start + seed + i``, wrapping inside the held-out range."""
    return [cfg.eval_seed_start + (seed + i) % cfg.eval_seeds for i in range(episodes)]


def summarize(results: list[EpisodeResult], seconds: float) -> dict[str, Any]:
    n = len(results)
    mean = lambda key: float(np.mean([getattr(r, key) for r in results])) if n else 0.0  # noqa: E731
    steps = int(sum(r.steps for r in results))
    out = {
        "episodes": n,
        "success_rate": mean("success"),
        "completion_rate": mean("route_completion"),
        "crash_rate": mean("crash"),
        "out_of_road_rate": mean("out_of_road"),
        "timeout_rate": mean("timeout"),
        "mean_return": mean("episode_return"),
        "mean_episode_steps": mean("steps"),
        "mean_speed_kmh": mean("mean_speed_kmh"),
        # decisions taken standing still, after the first (emts trace tells a stall on a free road from a wait in a jam)
        "stopped_share": (sum(r.stopped_decisions for r in results) / max(sum(r.decisions - 1 for r in results), 1)),
        "env_steps": steps,
        "decisions": int(sum(r.decisions for r in results)),
        "seconds": seconds,
        "steps_per_second": steps / seconds if seconds > 0 else 0.0,
    }
    tasks = sorted({r.task for r in results})
    if len(tasks) > 1:
        out["per_task"] = {t: {"episodes": sum(r.task == t for r in results),
                               "success_rate": float(np.mean([r.success for r in results if r.task == t])),
                               "completion_rate": float(np.mean([r.route_completion for r in results if r.task == t]))}
                           for t in tasks}
    return out


@dataclass(frozen=True)
class EvalRequest:
    env: EnvConfig
    policy: str
    episodes: int
    seed: int = 0
    workers: int = 1
    agent_overrides: tuple[str, ...] = ()  # SECTION.KEY=VALUE for trained runs (emts evaluate --agent)


def evaluate(req: EvalRequest, progress: bool = True) -> tuple[dict[str, Any], list[EpisodeResult]]:
    from tqdm import tqdm

    from emts.evaluation.agents import make_agent

    seeds = eval_seeds(req.env, req.episodes, req.seed)
    agent = make_agent(req.policy, req.agent_overrides)  # fail fast on a bad spec, in this process
    results: list[EpisodeResult] = []
    bar = tqdm(total=len(seeds), desc=f"{req.policy} on {req.env.scenario}", unit="ep", disable=not progress,
               dynamic_ncols=True)
    t0 = time.perf_counter()
    if req.workers <= 1:
        from emts.envs.scenarios import make_env

        env = make_env(req.env.scenario, config=req.env)
        try:
            for s in seeds:
                results.append(run_episode(env, agent, s))
                bar.update(1)
                bar.set_postfix(success=f"{np.mean([r.success for r in results]):.2f}")
        finally:
            env.close()
    else:
        from functools import partial

        from emts.envs.scenarios import make_env
        from emts.envs.vector import ProcessVectorEnv

        with ProcessVectorEnv(partial(make_env, req.env.scenario, req.env), min(req.workers, len(seeds))) as venv:
            for _, ok, res in venv.map_unordered(_episode_in_worker, [(req.policy, s, req.agent_overrides) for s in seeds]):
                if ok:
                    results.append(res)
                bar.update(1)
                bar.set_postfix(success=f"{np.mean([r.success for r in results]) if results else 0:.2f}")
            failures = [asdict(f) for f in venv.failures]
    bar.close()
    results.sort(key=lambda r: r.seed)
    summary = summarize(results, time.perf_counter() - t0)
    summary.update(scenario=req.env.scenario, policy=req.policy, seed=req.seed, workers=req.workers)
    if req.agent_overrides:
        summary["agent_overrides"] = list(req.agent_overrides)
    if req.workers > 1:
        summary["worker_failures"] = failures
    return summary, results
