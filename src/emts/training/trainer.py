"""The training loop: pipelined self-play, a learner at a fixed replay ratio, evaluation,
checkpoints, logs; resumable after any interruption (SIGKILL included).

One process plans for every env (batched search), trains, evaluates and checkpoints; envs run
in worker processes (MetaDrive) or in process (toy). Per env group round:

1. ``Collector.step_group``: wait for the group's skills, store finished episodes, plan and
   send the next decisions (the other groups' workers keep stepping meanwhile);
2. learner updates owed by the replay ratio (``ratio * new decisions / batch``, at most
   ``max_updates_per_round`` at once) -- they too overlap the workers' env steps;
3. logging (:class:`~emts.training.metrics.RunLogs`); evaluation and checkpoint when due.

Counters, schedules (functions of env steps), RNG states, optimiser and replay are all in
the checkpoint (:mod:`emts.training.checkpoint`), so ``emts train --resume DIR`` continues
where the last checkpoint was taken.
"""

from __future__ import annotations

import json
import sys
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from emts.config import from_dict, to_dict
from emts.episode import EpisodeResult
from emts.errors import UserError
from emts.training import build
from emts.training.actor import ActParams, Actor, search_settings
from emts.training.algorithms import algorithm_of
from emts.training.best import update_best
from emts.training.checkpoint import (
    RunRandomness,
    drop_interrupted_checkpoints,
    latest_checkpoint,
    read_training_checkpoint,
    restore_run,
    save_run,
)
from emts.training.config import TrainConfig, without_retired_options
from emts.training.evaluator import evaluate_greedy
from emts.training.learner import Learner, TrainingDiverged
from emts.training.metrics import RunLogs
from emts.training.parallel import LagStats, RoundResult, TimedPool, owe_updates, take_round
from emts.training.replay import ReplayBuffer, ReplayStore
from emts.training.scenarios import scenario_of
from emts.training.selfplay import Collector
from emts.training.targets import make_unroll_batch
from emts.utils.io import atomic_write_json


@dataclass
class Counters:
    env_steps: int = 0
    decisions: int = 0
    episodes: int = 0
    learner_steps: int = 0
    samples_trained: int = 0
    update_debt: float = 0.0
    wall_s: float = 0.0  # summed over all sessions of the run
    last_eval_steps: int = -1
    last_ckpt_steps: int = -1
    sessions: int = 0
    actor_restarts: int = 0  # self-play actors restarted after dying (process / ray backends)
    reanalysed: int = 0  # stored decisions searched again (targets.reanalyse_fraction)

    def to_json(self) -> dict:
        return dict(self.__dict__)


@dataclass
class TrainResult:
    run_dir: Path
    counters: Counters
    evals: list[dict] = field(default_factory=list)


class Trainer:
    """Build with :meth:`create` (new run) or :meth:`resume` (existing run directory)."""

    def __init__(self, cfg: TrainConfig, run_dir: Path, state: dict | None = None, ckpt_path: Path | None = None):
        from emts.utils.torchsetup import setup_torch

        self.cfg, self.run_dir = cfg, Path(run_dir)
        setup_torch(cfg.threads)
        self.parts = build.build_parts(cfg)
        self.adapter = self.parts.adapter
        settings = search_settings(cfg, self.adapter)
        self.net = build.new_network(cfg, self.parts, cfg.seed)
        algo = algorithm_of(cfg)
        # the algorithm's extra loss terms and batches (EfficientImitate: demonstrations, discriminator, bc)
        self.extension = algo.extension(cfg, scenario_of(cfg), self.net, self.adapter) if algo.extension else None
        self.learner = Learner(self.net, self.adapter, cfg.learner, cfg.experts.aux_loss_weight if algo.uses_skills else 0.0,
                               extra_terms=self.extension.loss_terms() if self.extension is not None else (),
                               seed=cfg.seed)
        self.actor = Actor(self.net, self.adapter, settings, seed=cfg.seed + 1)
        self.eval_actor = Actor(self.net, self.adapter, settings, seed=cfg.seed + 2)
        self.sample_rng = np.random.default_rng(cfg.seed + 3)
        self.seed_rng = np.random.default_rng(cfg.seed + 4)
        # reanalysis searches stored decisions again with the current network (targets.reanalyse_fraction)
        self.reanalyse_actor = Actor(self.net, self.adapter, settings, seed=cfg.seed + 5) \
            if cfg.targets.reanalyse_fraction > 0 else None
        self.randomness = RunRandomness(self.actor, self.eval_actor, self.learner, self.sample_rng, self.seed_rng,
                                        self.reanalyse_actor)
        self.spec = build.replay_spec(cfg, self.parts, settings.num_samples)
        self.store = ReplayStore(self.run_dir / "replay")
        self.replay = ReplayBuffer(self.spec, cfg.replay.capacity_decisions)
        self.counters = Counters()
        self.evals: list[dict] = []
        if state is not None:
            self._restore(state, ckpt_path)
        self.policy_kind = cfg.targets.policy_target if self.adapter.uses_experts else "visits"
        self.logs = RunLogs(self.run_dir, cfg.log.tensorboard, cfg.log.export_curve, f"{cfg.algo} on {cfg.scenario}")
        self.recent: deque[EpisodeResult] = deque(maxlen=50)  # the latest self-play episodes (train.csv means)
        self.last_losses: dict[str, float] = {}
        self.pool = self.eval_pool = self.collector = None
        self.actors = None  # the process / ray backend's self-play actors (emts.training.parallel)
        self.lag = LagStats()
        self.cpu = {"simulation": 0.0, "planning": 0.0, "learning": 0.0}  # CPU seconds, for `emts bench train`
        self._t0 = time.perf_counter()
        self._wall0 = self.counters.wall_s
        self._ckpt_time = time.perf_counter()
        self._next_log: int | None = None

    # -- construction ----------------------------------------------------------------------
    @classmethod
    def create(cls, cfg: TrainConfig, run_dir: str | Path) -> "Trainer":
        run_dir = Path(run_dir)
        check = algorithm_of(cfg).check
        if check is not None:
            check(cfg)  # e.g. missing demonstrations: fail before writing
        if latest_checkpoint(run_dir) is not None:
            raise UserError(f"{run_dir} already holds a training run; continue it with `emts train --resume {run_dir}` "
                            "or choose another --out")
        run_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_json(run_dir / "config.json", to_dict(cfg))
        RunLogs.remove(run_dir)
        return cls(cfg, run_dir)

    @classmethod
    def resume(cls, run_dir: str | Path, env_steps: int | None = None, log: dict | None = None,
               backend: dict | None = None) -> "Trainer":
        """Continue the run in ``run_dir``; ``env_steps`` may extend its budget, ``log`` change its
        logging, ``backend`` its self-play backend."""
        run_dir = Path(run_dir)
        if not run_dir.is_dir():
            raise UserError(f"cannot resume: {run_dir} is not a directory")
        ckpt = latest_checkpoint(run_dir)
        if ckpt is None:
            cfg_file = run_dir / "config.json"
            if not cfg_file.is_file():
                raise UserError(f"cannot resume: {run_dir} holds no training run (no config.json, no checkpoint)")
            cfg = _with_changes(json.loads(cfg_file.read_text()), env_steps, log, backend)
            sys.stderr.write(f"emts: note: {run_dir} has no checkpoint yet; starting it again from scratch\n")
            RunLogs.remove(run_dir)
            return cls(cfg, run_dir)
        state, _, _ = read_training_checkpoint(ckpt)
        cfg = _with_changes(state["config"], env_steps, log, backend)
        drop_interrupted_checkpoints(run_dir, ckpt)
        atomic_write_json(run_dir / "config.json", to_dict(cfg))  # what the run trains under now (its budget)
        return cls(cfg, run_dir, state, ckpt)

    def _restore(self, state: dict, ckpt: Path) -> None:
        self.replay = restore_run(ckpt, state, self.net, self.parts.network_config, self.learner.optimizer,
                                  self.randomness, self.store, self.cfg.replay.capacity_decisions)
        self.counters = Counters(**state["counters"])
        self.learner.steps = self.counters.learner_steps
        was, now = state.get("components", {}), self.component_names()
        if was and was != now:
            sys.stderr.write(f"emts: note: this run was trained with {was}, it continues with {now}\n")
        self.evals = list(state.get("evals", []))

    # -- schedules -------------------------------------------------------------------------
    def act_params(self, noise: bool = True) -> ActParams:
        t = self.counters.env_steps
        return ActParams(root=build.root_params(self.cfg, t), temperature=self.cfg.temperature.value(t),
                         noise=noise and self.cfg.search.exploration_fraction > 0,
                         random_child=self.cfg.selfplay.random_child_fraction if noise else 0.0,
                         simulations=self.cfg.search.simulations_at(t), value_scale=self.cfg.search.value_scale_at(t))

    def schedule_values(self) -> dict[str, float]:
        t = self.counters.env_steps
        return {"gamma": self.cfg.experts.gamma.value(t), "alpha": self.cfg.experts.alpha.value(t),
                "temperature": self.cfg.temperature.value(t)}

    # -- pieces of the loop ----------------------------------------------------------------
    def _on_trajectory(self, traj, episode: EpisodeResult) -> None:
        self.replay.add(traj)
        self.recent.append(episode)
        self.counters.episodes += 1

    def _learn(self, new_decisions: int) -> None:
        lc = self.cfg.learner
        if self.replay.num_decisions < lc.min_replay_decisions:
            return
        self.counters.update_debt += lc.replay_ratio * new_decisions / lc.batch_size
        n = min(int(self.counters.update_debt), lc.max_updates_per_round)
        self.counters.update_debt = min(self.counters.update_debt - n, 4.0 * lc.max_updates_per_round)
        for _ in range(n):
            self.learn_one()

    def learn_one(self) -> None:
        """One learner update (paying one owed update)."""
        lc = self.cfg.learner
        self.last_losses = self.learner.update(self.sample_batch(lc.batch_size))
        self.counters.learner_steps += 1
        self.counters.samples_trained += lc.batch_size

    def sample_batch(self, batch_size: int):
        """One training batch of unrolls from the agent's replay, or the algorithm's own batches
        (EfficientImitate mixes in expert demonstrations)."""
        if self.extension is not None:
            return self.extension.sample_batch(self.replay, batch_size, self.sample_rng)
        t = self.cfg.targets
        pos = self.replay.sample_positions(batch_size, self.sample_rng)
        if self.reanalyse_actor is not None:
            self.reanalyse(np.unique(pos[:max(1, round(t.reanalyse_fraction * batch_size))]))
        return make_unroll_batch(self.replay, pos, t.unroll_steps, t.discount, t.td_steps, self.policy_kind,
                                 t.posterior_lambda, t.posterior_visits,
                                 next_obs=self.cfg.learner.consistency_weight > 0)

    def reanalyse(self, positions: np.ndarray) -> None:
        """Search the stored decisions at flat replay ``positions`` [R] again with the current
        network (the root children are sampled afresh, with self-play's root noise and the
        schedules' present values) and write the new search statistics over the stored ones.
        What was executed (``action``, ``reward``) stays: only the targets are refreshed."""
        from emts.observation import from_replay

        d, cpu0 = self.replay.data, time.process_time()
        plan = self.reanalyse_actor.plan(from_replay(d, positions), self.act_params()._replace(random_child=0.0))
        fresh = {"root_value": plan.root_value, "children": plan.children, "visits": plan.visits, "valid": plan.valid,
                 "improved_policy": plan.improved_policy, "log_p_me": plan.log_p_me,
                 "expert_latents": plan.expert_latents}
        for name in self.replay.search_fields():
            d[name][positions] = fresh[name]
        self.counters.reanalysed += len(positions)
        self.cpu["reanalysis"] = self.cpu.get("reanalysis", 0.0) + time.process_time() - cpu0

    def _wall(self) -> float:
        return self._wall0 + time.perf_counter() - self._t0

    def _log_train(self) -> None:
        c, recent = self.counters, list(self.recent)
        mean = lambda key: float(np.mean([getattr(e, key) for e in recent])) if recent else 0.0  # noqa: E731
        row = {"env_steps": c.env_steps, "decisions": c.decisions, "episodes": c.episodes,
               "learner_steps": c.learner_steps, "wall_s": self._wall(),
               "env_steps_per_s": (c.env_steps - self._steps0) / max(time.perf_counter() - self._t0, 1e-9),
               "replay_decisions": self.replay.num_decisions, "replay_ratio": c.samples_trained / max(c.decisions, 1),
               "train_return": mean("episode_return"), "train_success": mean("success"),
               "train_completion": mean("route_completion"), **self.schedule_values(),
               **self.lag.row(), "actor_restarts": c.actor_restarts}
        for k, v in self.last_losses.items():
            row["entropy" if k == "entropy" else f"loss_{k}"] = v
        self.logs.train_row(row, c.env_steps)

    def evaluate(self) -> dict:
        if self.eval_pool is None:
            self.eval_pool = build.make_pool(self.cfg, min(self.cfg.eval.workers, self.cfg.eval.episodes))
        episodes: list[dict] = []
        summary = evaluate_greedy(self.eval_pool, self.eval_actor, build.eval_seeds(self.cfg), self.act_params(noise=False),
                                  episodes, groups=self.cfg.eval.groups)
        c = self.counters
        row = {"env_steps": c.env_steps, "decisions": c.decisions, "learner_steps": c.learner_steps,
               "wall_s": self._wall(), **summary, **self.schedule_values()}
        self.evals.append(row)
        self.logs.eval_row(row, episodes, c.env_steps)
        c.last_eval_steps = c.env_steps
        return row

    def checkpoint(self) -> Path:
        if not self.learner.parameters_finite():
            raise TrainingDiverged("the network weights became non-finite; the run stopped and its last good "
                                   "checkpoint is kept: lower --learner.lr and resume")
        c = self.counters
        c.wall_s = self._wall()
        state = {"config": to_dict(self.cfg), "counters": c.to_json(), "schedules": self.schedule_values(),
                 "evals": self.evals, "components": self.component_names()}
        path = save_run(self.run_dir, c.env_steps, state, self.net, self.learner.optimizer, self.randomness,
                        self.replay, self.store, self.cfg.checkpoint.keep, searches=self.reanalyse_actor is not None)
        c.last_ckpt_steps = c.env_steps
        self._ckpt_time = time.perf_counter()
        if self.evals and self.evals[-1]["env_steps"] == c.env_steps:  # right after an evaluation
            update_best(self.run_dir, path)
        return path

    def component_names(self) -> dict:
        from emts.training.components import component_name

        return {"decoder": component_name(self.parts.decoder) if self.parts.decoder is not None else None,
                "experts": component_name(self.parts.experts) if self.parts.experts is not None else None}

    def _due(self) -> None:
        """Evaluate (and checkpoint) or only checkpoint, when their interval has passed."""
        c, cfg = self.counters, self.cfg
        if c.env_steps - c.last_eval_steps >= cfg.eval.every_env_steps:
            self.evaluate()
            self.checkpoint()
        elif (c.env_steps - c.last_ckpt_steps >= cfg.checkpoint.every_env_steps
              or time.perf_counter() - self._ckpt_time >= 60.0 * cfg.checkpoint.every_minutes):
            self.checkpoint()

    def _start_session(self) -> None:
        from emts.utils.run_info import write_run_info

        cfg, c = self.cfg, self.counters
        c.sessions += 1
        self._steps0 = c.env_steps
        self._run_info = dict(algo=cfg.algo, components=self.component_names(), session=c.sessions,
                              resumed_from_env_steps=c.env_steps if c.sessions > 1 else None,
                              replay_bytes_per_decision=self.replay.bytes_per_decision(), backend=cfg.backend,
                              conv_bf16=self.net.conv_bf16)
        write_run_info(self.run_dir, cfg, cfg.seed, **self._run_info, actor_restarts=c.actor_restarts)
        self.logs.open(c.env_steps, evaluated=c.last_eval_steps >= 0)

    # -- the loop --------------------------------------------------------------------------
    def run(self) -> TrainResult:
        from tqdm import tqdm

        cfg, c = self.cfg, self.counters
        _sigterm_as_interrupt()
        self._start_session()
        bar = tqdm(total=cfg.env_steps, initial=min(c.env_steps, cfg.env_steps), unit="step", dynamic_ncols=True,
                   disable=not cfg.log.progress, desc=f"{cfg.algo} {cfg.scenario}", smoothing=0.05)
        try:
            if cfg.eval.at_start and c.last_eval_steps < 0:
                self.evaluate()
            if c.last_ckpt_steps < 0:
                self.checkpoint()
            self._bar_postfix(bar)
            if c.env_steps < cfg.env_steps:
                self.train_until(lambda: c.env_steps >= cfg.env_steps, bar)
            if c.last_eval_steps != c.env_steps:
                self.evaluate()
            if c.last_ckpt_steps != c.env_steps:
                self.checkpoint()
            self._log_train()
            self._bar_postfix(bar)
        except KeyboardInterrupt:  # Ctrl-C or SIGTERM: keep what was learned, then stop
            if self.counters.env_steps != self.counters.last_ckpt_steps:
                sys.stderr.write("\nemts: interrupted; writing a checkpoint (resume with `emts train --resume "
                                 f"{self.run_dir}`)\n")
                self.checkpoint()
            raise
        finally:
            bar.close()
            self.close()
        return TrainResult(self.run_dir, self.counters, self.evals)

    def train_until(self, done, bar=None) -> None:
        """Self-play and learning until ``done()``: in turn (``backend: serial``) or side by side
        (process / ray: :mod:`emts.training.parallel`); logs, evaluates and checkpoints when due."""
        if self._next_log is None:
            self._next_log = self.counters.decisions + self.cfg.log.every_decisions
        if self.cfg.backend != "serial":
            from emts.training import parallel

            return parallel.train_until(self, done, bar)
        c = self.counters
        if self.collector is None:
            self.collector = self._start_selfplay()
        while not done():
            for g in range(len(self.collector.groups)):
                cpu0, sim0 = time.process_time(), self.pool.sim_cpu_s
                rs = self.collector.step_group(g, self.act_params())
                cpu1 = time.process_time()
                sim = self.pool.sim_cpu_s - sim0
                self.cpu["simulation"] += sim
                self.cpu["planning"] += cpu1 - cpu0 - (sim if self._local_envs else 0.0)
                c.env_steps += rs.env_steps
                c.decisions += rs.decisions
                if bar is not None:
                    bar.update(rs.env_steps)
                self._learn(rs.decisions)
                self.cpu["learning"] += time.process_time() - cpu1
                self.after_progress(bar)
                if done():
                    break

    def take_round(self, r: RoundResult, bar=None) -> None:
        """One actor round (process / ray backends) into replay and counters."""
        take_round(self, r)
        if bar is not None:
            bar.update(r.env_steps)

    def after_progress(self, bar=None) -> None:
        """train.csv row, evaluation and checkpoint when due."""
        c = self.counters
        if c.decisions >= self._next_log:
            self._log_train()
            self._next_log = c.decisions + self.cfg.log.every_decisions
        self._due()
        if bar is not None:
            self._bar_postfix(bar)

    def make_actors(self):
        """The self-play actors of the process or ray backend (:mod:`emts.training.parallel`)."""
        from emts.training.parallel import ProcessActors, actor_seed, net_weights

        cfg, c = self.cfg, self.counters
        weights = net_weights(self.net)
        seed_of = lambda i, inc: actor_seed(cfg.seed, i, c.sessions, inc)  # noqa: E731
        if cfg.backend == "ray":
            from emts.training.ray_backend import RayActors

            return RayActors(to_dict(cfg), cfg.ray, seed_of, weights, c.learner_steps, self.write_actor_pids)
        return ProcessActors(to_dict(cfg), cfg.selfplay.actors, seed_of, weights, c.learner_steps,
                             self.write_actor_pids)

    def write_actor_pids(self, pids: list[int]) -> None:
        """RUN/actors.json: the self-play actors' process ids (for operators; the fault tests kill one)."""
        atomic_write_json(self.run_dir / "actors.json", {"backend": self.cfg.backend, "pids": list(pids),
                                                         "restarts": self.counters.actor_restarts})

    def _start_selfplay(self) -> Collector:
        """Self-play (see docs/design.md, "A self-play backend"): envs, the actor, replay hand-off."""
        from emts.training.selfplay import LocalEnvPool

        self.pool = TimedPool(build.make_pool(self.cfg, self.cfg.selfplay.workers))
        self._local_envs = isinstance(self.pool.pool, LocalEnvPool)  # their CPU is this process's
        seed_limit = build.train_seed_limit(self.cfg)
        collector = Collector(self.pool, self.actor, self.spec, self.cfg.selfplay.groups,
                              lambda: int(self.seed_rng.integers(0, seed_limit)), self._on_trajectory,
                              self.cfg.targets.timeout_is_terminal)
        collector.start(self.act_params())
        return collector

    def _bar_postfix(self, bar) -> None:
        last = self.evals[-1] if self.evals else None
        post = {"success": f"{last['success_rate']:.2f}" if last else "-",
                "compl": f"{last['completion_rate']:.2f}" if last else "-"}
        if self.recent:
            post["train_ret"] = f"{np.mean([e.episode_return for e in self.recent]):.1f}"
        bar.set_postfix(post, refresh=False)

    def close(self) -> None:
        if self.actors is not None:
            try:
                self.actors.close()
            finally:
                self.actors = None
            from emts.utils.run_info import write_run_info

            # the session's actor restarts (also in train.csv and the checkpoint's counters)
            write_run_info(self.run_dir, self.cfg, self.cfg.seed, **self._run_info,
                           actor_restarts=self.counters.actor_restarts)
        if self.collector is not None:
            self.collector.close()
            self.collector = None
        for pool in (self.pool, self.eval_pool):
            if pool is not None:
                try:
                    pool.close()
                except Exception:
                    pass
        self.pool = self.eval_pool = None
        self.logs.close()


def _sigterm_as_interrupt() -> None:
    """SIGTERM (e.g. a job scheduler stopping the run) takes the Ctrl-C path: checkpoint, then exit."""
    import signal
    import threading

    if threading.current_thread() is threading.main_thread():
        def handler(signum, frame):
            raise KeyboardInterrupt

        signal.signal(signal.SIGTERM, handler)


def _with_changes(stored: dict, env_steps: int | None, log: dict | None, backend: dict | None = None) -> TrainConfig:
    """A stored run config (retired options dropped) with a new budget, logging and self-play
    backend (``{"backend": "ray", "ray": {...}}``: how a run is computed, not what it learns)."""
    d = to_dict(from_dict(TrainConfig, without_retired_options(stored)))
    if env_steps is not None:
        d["env_steps"] = int(env_steps)
    d["log"] = {**d["log"], **(log or {})}
    backend = backend or {}
    if backend.get("backend"):
        d["backend"] = backend["backend"]
    d["ray"] = {**d["ray"], **backend.get("ray", {})}
    return from_dict(TrainConfig, d)


def train(cfg: TrainConfig, out: str | Path) -> TrainResult:
    return Trainer.create(cfg, out).run()


def resume(run_dir: str | Path, env_steps: int | None = None, log: dict | None = None,
           backend: dict | None = None) -> TrainResult:
    return Trainer.resume(run_dir, env_steps, log, backend).run()
