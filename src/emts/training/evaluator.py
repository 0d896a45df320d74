"""Periodic greedy evaluation on held-out seeds, batched over an env pool."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from emts import observation
from emts.episode import EpisodeResult, EpisodeTally
from emts.training.actor import ActParams, Actor


def evaluate_greedy(pool, actor: Actor, seeds: Sequence[int], params: ActParams, episodes: list | None = None,
                    groups: int = 1) -> dict:
    """Run one episode per seed (greedy: temperature 0, no noise); the pool's envs take seeds in turn.
    ``episodes``, if given, receives one dict per episode (in the order they finished).

    ``groups`` > 1 splits the envs into that many groups stepped in turn: while one group's
    envs simulate, the search plans for the next group (as self-play does), so planning and
    simulation overlap instead of waiting for each other. Each episode is the same greedy
    policy either way; the roots searched together (and so the draws of the shared RNG) differ."""
    params = params._replace(temperature=0.0, noise=False)
    n_envs = min(pool.num_envs, len(seeds))
    groups = max(1, min(int(groups), n_envs))
    members = [list(range(g, n_envs, groups)) for g in range(groups)]  # env indices of each group
    queue = list(seeds)[::-1]
    active: dict[int, dict] = {}
    stepping: dict[int, list[int]] = {}  # group -> its envs whose step is in flight
    results = []

    def start(indices: list[int]) -> None:
        s = [queue.pop() for _ in indices]
        obs, infos = pool.reset(s, indices)
        for j, i in enumerate(indices):
            active[i] = {"obs": observation.from_env(obs[j], infos[j]), "tally": EpisodeTally.start(s[j], infos[j])}

    def plan_and_send(g: int) -> None:
        idx = [i for i in members[g] if i in active]
        if not idx:
            return
        plan = actor.plan(observation.stack([active[i]["obs"] for i in idx]), params)
        # no auto-reset: finished envs take the next queued seed below
        pool.send_step(idx, plan.env_actions, [None] * len(idx))
        stepping[g] = idx

    def receive(g: int) -> None:
        idx = stepping.pop(g)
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

    start(list(range(n_envs)))
    for g in range(groups):
        plan_and_send(g)
    while stepping:
        for g in range(groups):
            if g in stepping:
                receive(g)
                plan_and_send(g)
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
