"""Self-play collection: envs in worker processes, the batched search in this process.

The envs are split into ``groups``; each group's decisions are planned by one batched search
and sent to its workers asynchronously, so while group A's workers execute their skills the
main process plans group B (and runs learner updates). ``Collector.step_group(g)`` waits for
group g's results, records them, closes finished episodes into replay trajectories, resets
those envs, plans the group's next decisions and sends them.

Env pools (same interface): :class:`ProcessEnvPool` (``ProcessVectorEnv`` + asynchronous
per-group stepping; a dead or hung worker is restarted and its episode cut) and
:class:`LocalEnvPool` (envs in this process, for the toy task and tests).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, NamedTuple, Sequence

import numpy as np

from emts import observation
from emts.envs.vector import ProcessVectorEnv
from emts.episode import EpisodeResult, EpisodeTally
from emts.observation import Observation
from emts.training.actor import ActParams, Actor, Plan
from emts.training.replay import ReplaySpec, Trajectory
from emts.training.worker_fns import step_autoreset

StepResult = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[dict]]  # obs, reward, term, trunc, infos


class LocalEnvPool:
    """Envs stepped in this process; ``send_step`` only stores the actions, ``recv_step`` runs them."""

    def __init__(self, env_fns: Sequence[Callable[[], Any]]):
        self.envs = [fn() for fn in env_fns]
        self.num_envs = len(self.envs)
        self._pending: dict[int, tuple[np.ndarray, int]] = {}
        self.failures: list = []

    def reset(self, seeds: Sequence[int], indices: Sequence[int]) -> tuple[np.ndarray, list[dict]]:
        out = [self.envs[i].reset(seed=int(s)) for i, s in zip(indices, seeds)]
        return np.stack([o for o, _ in out]), [info for _, info in out]

    def send_step(self, indices: Sequence[int], actions: np.ndarray, next_seeds: Sequence[int | None]) -> None:
        """Queue one decision per env; an env whose episode ends resets itself with its next seed (None: not)."""
        for i, a, s in zip(indices, actions, next_seeds):
            self._pending[i] = (a, s)

    def recv_step(self, indices: Sequence[int]) -> StepResult:
        return _stack([step_autoreset(self.envs[i], *self._pending.pop(i)) for i in indices])

    def close(self) -> None:
        for e in self.envs:
            e.close()


class ProcessEnvPool(ProcessVectorEnv):
    """``ProcessVectorEnv`` with asynchronous stepping (and resetting) of a subset of its workers."""

    def send_step(self, indices: Sequence[int], actions: np.ndarray, next_seeds: Sequence[int | None]) -> None:
        self._sent = getattr(self, "_sent", {})
        for i, a, s in zip(indices, actions, next_seeds):
            try:
                self._conns[i].send(("call", (step_autoreset, (np.asarray(a), s))))
                self._sent[i] = True
            except (BrokenPipeError, OSError):
                self._sent[i] = False

    def recv_step(self, indices: Sequence[int]) -> StepResult:
        """Results of the sent decisions; a dead or hung worker is restarted and reported as
        ``info["worker_failure"]`` (truncated; the caller must reset that slot)."""
        res = []
        for i in indices:
            ok = self._sent.pop(i, False)
            status, payload = self._recv(i, self.timeout_s) if ok else ("died", "pipe closed")
            if status == "ok":
                res.append(payload)
            else:
                reason = status if status != "error" else "error: " + payload.strip().splitlines()[-1]
                self._restart(i, reason)
                res.append((None, 0.0, False, True, {"worker_failure": reason, "skill_steps": 0}))
        return _stack(res)


def _stack(res: list) -> StepResult:
    shape = next((np.shape(o) for o, *_ in res if o is not None), (0,))
    obs = np.stack([o if o is not None else np.zeros(shape, np.uint8) for o, *_ in res])
    return (obs, np.array([r for _, r, *_ in res], np.float64), np.array([te for _, _, te, _, _ in res], bool),
            np.array([tr for *_, tr, _ in res], bool), [info for *_, info in res])


# -- episode bookkeeping -----------------------------------------------------------------------


EpisodeStats = EpisodeResult  # the outcome of one finished self-play episode (emts.episode)


@dataclass
class _Slot:
    """One env's running episode."""

    seed: int = 0
    obs: Observation | None = None  # unbatched: what the next decision is planned from
    records: list = field(default_factory=list)  # per decision: dict of replay fields
    tally: EpisodeTally = field(default_factory=EpisodeTally)


class RoundStats(NamedTuple):
    env_steps: int
    decisions: int
    episodes: list[EpisodeResult]


def _record(plan: Plan, i: int, obs: Observation, spec: ReplaySpec) -> dict:
    rec = {**observation.to_replay(obs, spec.inputs), "action": plan.action[i], "root_value": plan.root_value[i],
           "children": plan.children[i], "visits": plan.visits[i], "valid": plan.valid[i]}
    if spec.improved_policy:
        rec["improved_policy"] = plan.improved_policy[i]
    if spec.num_experts:
        rec["log_p_me"] = plan.log_p_me[i]
        rec["expert_latents"] = plan.expert_latents[i]
    return rec


def _trajectory(records: list[dict], spec: ReplaySpec, terminal: bool, bootstrap: float) -> Trajectory:
    data = {}
    for name, (shape, dtype) in spec.fields.items():
        data[name] = np.asarray([r[name] for r in records], dtype=dtype).reshape(len(records), *shape)
    return Trajectory(data, terminal, bootstrap)


class Collector:
    """Self-play over an env pool split into groups; see the module docstring."""

    def __init__(self, pool, actor: Actor, spec: ReplaySpec, groups: int, seed_fn: Callable[[], int],
                 on_trajectory: Callable[[Trajectory, EpisodeResult], None], timeout_is_terminal: bool = True):
        self.pool = pool
        self.actor = actor
        self.spec = spec
        n = pool.num_envs
        groups = max(1, min(groups, n))
        self.groups = [list(g) for g in np.array_split(np.arange(n), groups)]
        self.seed_fn = seed_fn
        self.on_trajectory = on_trajectory
        self.timeout_is_terminal = timeout_is_terminal
        self.slots = [_Slot() for _ in range(n)]
        self._plans: dict[int, Plan] = {}
        self._next_seeds: dict[int, int] = {}  # seed each env resets itself with if its episode ends

    def start(self, params: ActParams) -> None:
        idx = list(range(self.pool.num_envs))
        self._reset(idx)
        for g in range(len(self.groups)):
            self._plan_and_send(g, params)

    def _reset(self, indices: list[int]) -> None:
        seeds = [int(self.seed_fn()) for _ in indices]
        obs, infos = self.pool.reset(seeds, indices)
        for j, i in enumerate(indices):
            self.slots[i] = _Slot(seed=seeds[j], obs=observation.from_env(obs[j], infos[j]),
                                  tally=EpisodeTally.start(seeds[j], infos[j]))

    def _plan_and_send(self, g: int, params: ActParams) -> None:
        idx = self.groups[g]
        plan = self.actor.plan(observation.stack([self.slots[i].obs for i in idx]), params)
        self._plans[g] = plan
        seeds = [int(self.seed_fn()) for _ in idx]
        self._next_seeds.update(zip(idx, seeds))
        self.pool.send_step(idx, plan.env_actions, seeds)

    def step_group(self, g: int, params: ActParams) -> RoundStats:
        """Collect group g's step, store finished episodes, plan and send its next decisions."""
        idx = self.groups[g]
        plan = self._plans.pop(g)
        obs, rew, term, trunc, infos = self.pool.recv_step(idx)
        env_steps, episodes, ended, cut_values = 0, [], [], {}
        for j, i in enumerate(idx):
            slot, info = self.slots[i], infos[j]
            n = int(info.get("skill_steps", 1))
            env_steps += n
            failed = "worker_failure" in info
            if not failed:
                rec = _record(plan, j, slot.obs, self.spec)
                rec["reward"], rec["steps"] = float(rew[j]), n
                slot.records.append(rec)
                slot.tally.decide()
                slot.tally.add(float(rew[j]), info, n)
                slot.obs = observation.from_env(obs[j], info)
            if failed or term[j] or trunc[j]:
                ended.append((i, info, bool(term[j]), bool(trunc[j]), failed, float(plan.root_value[j])))
        # a cut episode (not terminal) bootstraps from the network's value of its last observation
        cuts = [e for e in ended if not e[2] and not e[4] and not (self.timeout_is_terminal and e[1].get("timeout"))]
        if cuts:
            values = self.actor.value_of(observation.stack([self.slots[i].obs for i, *_ in cuts]))
            cut_values = {i: float(v) for (i, *_), v in zip(cuts, values)}
        for i, info, te, tr, failed, searched_value in ended:
            slot = self.slots[i]
            terminal = (te or (bool(info.get("timeout")) and self.timeout_is_terminal)) and not failed
            if failed:
                # the failed decision has no outcome and was not recorded: the trajectory ends at the
                # observation it was planned from, whose search value is the bootstrap
                boot = searched_value
            else:
                boot = 0.0 if terminal else cut_values.get(i, 0.0)
            stats = slot.tally.result(info, worker_failure=failed)
            if slot.records:
                self.on_trajectory(_trajectory(slot.records, self.spec, terminal, boot), stats)
            episodes.append(stats)
        failed_slots = []
        for i, info, te, tr, failed, _ in ended:
            if failed or "reset_obs" not in info:
                failed_slots.append(i)
            else:
                self.slots[i] = _Slot(seed=self._next_seeds[i],
                                      obs=observation.from_env(info["reset_obs"], info["reset_info"]),
                                      tally=EpisodeTally.start(self._next_seeds[i], info["reset_info"]))
        if failed_slots:  # a restarted worker is reset here (rare)
            self._reset(failed_slots)
        decisions = len(idx) - sum(1 for e in ended if e[4])
        self._plan_and_send(g, params)
        return RoundStats(env_steps, decisions, episodes)

    def close(self) -> None:
        # collect in-flight steps so workers are idle before the pool closes
        for g in list(self._plans):
            try:
                self.pool.recv_step(self.groups[g])
            except Exception:
                pass
            self._plans.pop(g, None)
