"""Periodic greedy evaluation on held-out seeds, batched over an env pool."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from emts import observation
from emts.episode import EpisodeResult, EpisodeTally
from emts.training.actor import ActParams, Actor


def evaluate_greedy(pool, actor: Actor, seeds: Sequence[int], params: ActParams, episodes: list | None = None) -> dict:
    """Run one episode per seed (greedy: temperature 0, no noise); the pool's envs take seeds in turn.
    ``episodes``, if given, receives one dict per episode (in the order they finished)."""
    params = params._replace(temperature=0.0, noise=False)
    n_envs = min(pool.num_envs, len(seeds))
    queue = list(seeds)[::-1]
    active: dict[int, dict] = {}
    results = []

    def start(indices: list[int]) -> None:
        s = [queue.pop() for _ in indices]
        obs, infos = pool.reset(s, indices)
        for j, i in enumerate(indices):
            active[i] = {"obs": observation.from_env(obs[j], infos[j]), "tally": EpisodeTally.start(s[j], infos[j])}

    start(list(range(n_envs)))
    while active:
        idx = sorted(active)
        plan = actor.plan(observation.stack([active[i]["obs"] for i in idx]), params)
        # no auto-reset: finished envs take the next queued seed below
        pool.send_step(idx, plan.env_actions, [None] * len(idx))
        obs, rew, term, trunc, infos = pool.recv_step(idx)
        restart = []
        for j, i in enumerate(idx):
            ep, info = active[i], infos[j]
            ep["tally"].decide()
            ep["tally"].add(float(rew[j]), info, int(info.get("skill_steps", 1)))
            ep["obs"] = observation.from_env(obs[j], info)
            if term[j] or trunc[j]:
                results.append(episode_row(ep["tally"].result(info, worker_failure="worker_failure" in info)))
                del active[i]
                if len(restart) < len(queue):  # several envs can finish at once with fewer seeds left
                    restart.append(i)
        if restart:
            start(restart)
    if episodes is not None:
        episodes.extend(results)
    return summarize(results)


def episode_row(r: EpisodeResult) -> dict:
    """One evaluation episode as its eval_episodes.csv row (metrics.EVAL_EPISODE_FIELDS)."""
    return {"seed": r.seed, "return": r.episode_return, "steps": r.steps, "failed": r.worker_failure, "success": r.success,
            "crash": r.crash, "out_of_road": r.out_of_road, "timeout": r.timeout, "route_completion": r.route_completion}


def summarize(results: list[dict]) -> dict:
    ok = [r for r in results if not r["failed"]] or results
    mean = lambda k: float(np.mean([float(r[k]) for r in ok])) if ok else 0.0  # noqa: E731
    return {"episodes": len(ok), "success_rate": mean("success"), "completion_rate": mean("route_completion"),
            "crash_rate": mean("crash"), "out_of_road_rate": mean("out_of_road"), "timeout_rate": mean("timeout"),
            "mean_return": mean("return"), "mean_episode_steps": mean("steps"),
            "worker_failures": sum(bool(r["failed"]) for r in results)}
