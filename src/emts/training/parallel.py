"""Self-play actors beside the learner: ``--backend process`` (and the loop ``--backend ray`` shares).

The learner (the trainer's process: replay, updates, checkpoints, evaluation) and N self-play
actors (each an env pool, its own copy of the network and a :class:`~emts.training.selfplay.Collector`)
run side by side and exchange only two things:

* the learner asks an actor for a *round* (one decision of every env group, the acting
  parameters of the current env step attached) and gets back a :class:`RoundResult`:
  finished episodes as ``(Trajectory, EpisodeResult)``, env steps, decisions, the weights
  version it planned with, and the CPU seconds it spent planning and simulating;
* every ``selfplay.weights_every_updates`` learner updates the learner publishes its weights
  (numpy arrays, version = learner step); an actor loads them before its next round.

The replay ratio holds as in the serial loop: each received decision adds
``replay_ratio / batch_size`` owed updates; the learner works while it owes one and waits for
rounds otherwise, and it asks for new rounds only while it owes fewer than
``learner.max_updates_per_round``, each actor holding at most ``selfplay.rounds_ahead``
requests -- so actors wait when they run ahead by more than that. Policy lag (learner step
minus the weights version of a round) is logged in train.csv.

Faults: an actor process that dies (even by SIGKILL) is seen through its process sentinel,
restarted with the current weights and counted (``counters.actor_restarts``, train.csv); its
unfinished episodes are lost, nothing the learner holds is. When the learner dies, its actors
see their pipe close and exit; the run resumes from its last checkpoint.
"""

from __future__ import annotations

import os
import queue
import sys
import threading
import time
from typing import Any, Callable, NamedTuple

import numpy as np

from emts.episode import EpisodeResult
from emts.training.replay import Trajectory


class RoundResult(NamedTuple):
    """One actor round: every env group stepped once."""

    actor: int
    env_steps: int
    decisions: int
    episodes: list  # [(Trajectory, EpisodeResult)]
    version: int  # learner step of the weights the round was planned with
    plan_cpu_s: float  # CPU seconds of the actor process (search, bookkeeping), in-process envs excluded
    sim_cpu_s: float  # CPU seconds the envs spent stepping (worker processes or in process)
    pid: int = 0  # the actor's process (a restarted actor has a new one)


def net_weights(net) -> dict[str, np.ndarray]:
    """The network's state as plain numpy arrays (what an actor loads)."""
    return {k: v.detach().cpu().numpy().copy() for k, v in net.state_dict().items()}


def actor_seed(run_seed: int, index: int, session: int, incarnation: int) -> int:
    """Each actor of each session and restart draws its own episodes and search noise."""
    return int(np.random.SeedSequence([run_seed, index, session, incarnation]).generate_state(1)[0])


class TimedPool:
    """An env pool that sums the CPU seconds its envs report (``info["sim_cpu_s"]``)."""

    def __init__(self, pool):
        self.pool = pool
        self.sim_cpu_s = 0.0

    def __getattr__(self, name):
        return getattr(self.pool, name)

    def recv_step(self, indices):
        res = self.pool.recv_step(indices)
        self.sim_cpu_s += sum(float(info.get("sim_cpu_s", 0.0)) for info in res[4])
        return res

    def reset(self, seeds, indices):
        return self.pool.reset(seeds, indices)

    def send_step(self, indices, actions, next_seeds):
        return self.pool.send_step(indices, actions, next_seeds)

    def close(self):
        return self.pool.close()


class SelfPlayWorker:
    """One actor's self-play: its env pool, its own network copy, the Collector."""

    def __init__(self, cfg_dict: dict, index: int, seed: int, weights: dict | None = None, version: int = 0):
        from emts.config import from_dict
        from emts.training import build
        from emts.training.actor import Actor, search_settings
        from emts.training.config import TrainConfig
        from emts.training.selfplay import Collector, LocalEnvPool
        from emts.utils.torchsetup import setup_torch

        cfg = from_dict(TrainConfig, cfg_dict)
        setup_torch(1)
        self.index = index
        parts = build.build_parts(cfg)
        self.net = build.new_network(cfg, parts, cfg.seed).eval()
        self.version = -1
        if weights is not None:
            self.load_weights(weights, version)
        actor = Actor(self.net, parts.adapter, search_settings(cfg, parts.adapter), seed=seed)
        spec = build.replay_spec(cfg, parts, actor.k)
        seed_rng = np.random.default_rng(seed + 1)
        limit = build.train_seed_limit(cfg)
        self.pool = TimedPool(build.make_pool(cfg, cfg.selfplay.workers))
        self.local_envs = isinstance(self.pool.pool, LocalEnvPool)  # their CPU is this process's
        self._done: list = []
        self.collector = Collector(self.pool, actor, spec, cfg.selfplay.groups,
                                   lambda: int(seed_rng.integers(0, limit)),
                                   lambda traj, ep: self._done.append((traj, ep)), cfg.targets.timeout_is_terminal)
        self._started = False

    def load_weights(self, weights: dict, version: int) -> None:
        import torch

        self.net.load_state_dict({k: torch.from_numpy(np.array(v)) for k, v in weights.items()})  # a writable copy
        self.net.eval()
        self.version = int(version)

    def collect(self, params) -> RoundResult:
        cpu0, sim0 = time.process_time(), self.pool.sim_cpu_s
        if not self._started:
            self.collector.start(params)
            self._started = True
        steps = decisions = 0
        for g in range(len(self.collector.groups)):
            rs = self.collector.step_group(g, params)
            steps += rs.env_steps
            decisions += rs.decisions
        sim = self.pool.sim_cpu_s - sim0
        plan = time.process_time() - cpu0 - (sim if self.local_envs else 0.0)
        done, self._done = self._done, []
        return RoundResult(self.index, steps, decisions, done, self.version, max(plan, 0.0), sim, os.getpid())

    def close(self) -> None:
        try:
            self.collector.close()
        finally:
            self.pool.close()


# -- the process backend ----------------------------------------------------------------------------


def _actor_main(conn, cfg_dict: dict, index: int, seed: int, weights: dict, version: int) -> None:
    """An actor process: rounds on request, weights when sent; exits when the learner's pipe closes."""
    import signal
    import traceback

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C goes to the learner, which stops us
    worker = None
    try:
        worker = SelfPlayWorker(cfg_dict, index, seed, weights, version)
        while True:
            kind, *payload = conn.recv()
            if kind == "weights":
                worker.load_weights(*payload)
            elif kind == "collect":
                conn.send(("round", worker.collect(payload[0])))
            else:
                break
    except (EOFError, BrokenPipeError, ConnectionResetError, KeyboardInterrupt):
        pass  # the learner is gone
    except Exception:
        try:
            conn.send(("error", traceback.format_exc()))
        except Exception:
            pass
    finally:
        if worker is not None:
            try:
                worker.close()
            except Exception:
                pass


class ActorError(RuntimeError):
    """An actor raised (a bug, not a fault): restarting it would fail again."""


class _Outbox:
    """Messages to one actor, sent from a thread: a multi-megabyte weights message must not block
    the learner while the actor is busy with a round."""

    def __init__(self, conn):
        self.conn = conn
        self.q: queue.SimpleQueue = queue.SimpleQueue()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        while True:
            msg = self.q.get()
            if msg is None:
                return
            try:
                self.conn.send(msg)
            except (OSError, BrokenPipeError, ValueError):
                return

    def put(self, msg):
        self.q.put(msg)

    def stop(self):
        self.q.put(None)


class ProcessActors:
    """N actor processes (spawned; each with its own env workers) talking over pipes."""

    name = "process"

    def __init__(self, cfg_dict: dict, n: int, seed_of: Callable[[int, int], int], weights: dict, version: int,
                 on_pids: Callable[[list[int]], None] | None = None):
        import multiprocessing as mp

        self._ctx = mp.get_context("spawn")
        self.cfg_dict, self.n, self.seed_of, self.on_pids = cfg_dict, n, seed_of, on_pids
        self.weights, self.version = weights, version
        self.incarnation = [0] * n
        self.inflight = [0] * n
        self.restarts = 0
        self.procs: list = [None] * n
        self.conns: list = [None] * n
        self.outboxes: list = [None] * n
        for i in range(n):
            self._spawn(i)
        self._report_pids()

    def _spawn(self, i: int) -> None:
        parent, child = self._ctx.Pipe(duplex=True)
        p = self._ctx.Process(target=_actor_main, name=f"emts-actor-{i}",
                              args=(child, self.cfg_dict, i, self.seed_of(i, self.incarnation[i]), self.weights,
                                    self.version))
        p.start()
        child.close()
        self.procs[i], self.conns[i], self.outboxes[i] = p, parent, _Outbox(parent)
        self.inflight[i] = 0

    def _report_pids(self) -> None:
        if self.on_pids is not None:
            self.on_pids([p.pid for p in self.procs])

    def pids(self) -> list[int]:
        return [p.pid for p in self.procs]

    def submit(self, i: int, params) -> None:
        self.outboxes[i].put(("collect", params))
        self.inflight[i] += 1

    def publish(self, weights: dict, version: int) -> None:
        self.weights, self.version = weights, version
        for box in self.outboxes:
            box.put(("weights", weights, version))

    def _restart(self, i: int, why: str) -> None:
        self.restarts += 1
        sys.stderr.write(f"emts: self-play actor {i} {why}; restarting it (restart {self.restarts})\n")
        self.outboxes[i].stop()
        try:
            self.conns[i].close()
        except OSError:
            pass
        self.procs[i].join(timeout=5)
        self.incarnation[i] += 1
        self._spawn(i)
        self._report_pids()

    def poll(self, timeout: float) -> list[RoundResult]:
        from multiprocessing.connection import wait

        out: list[RoundResult] = []
        ready = wait([c for c in self.conns] + [p.sentinel for p in self.procs], timeout)
        if not ready:
            return out
        for i in range(self.n):
            conn, dead = self.conns[i], False
            try:
                while conn.poll():
                    kind, payload = conn.recv()
                    if kind == "error":
                        raise ActorError(f"self-play actor {i} failed:\n{payload}")
                    out.append(payload)
                    self.inflight[i] -= 1
            except (EOFError, OSError):
                dead = True
            if dead or self.procs[i].exitcode is not None:
                self._restart(i, f"died (exit code {self.procs[i].exitcode})")
        return out

    def close(self) -> None:
        for box in self.outboxes:
            if box is not None:
                box.put(("stop",))
                box.stop()
        deadline = time.monotonic() + 20
        for p in self.procs:
            if p is not None:
                p.join(timeout=max(0.1, deadline - time.monotonic()))
        for p in self.procs:
            if p is not None and p.is_alive():
                p.kill()
                p.join(timeout=5)
        for c in self.conns:
            if c is not None:
                c.close()


# -- the loop ---------------------------------------------------------------------------------------


class LagStats:
    """Policy lag of the rounds since the last train.csv row."""

    def __init__(self):
        self.total, self.n, self.max = 0, 0, 0

    def add(self, lag: int) -> None:
        self.total += lag
        self.n += 1
        self.max = max(self.max, lag)

    def row(self) -> dict:
        out = {"policy_lag": self.total / self.n if self.n else 0.0, "policy_lag_max": self.max}
        self.total, self.n, self.max = 0, 0, 0
        return out


def train_until(tr, done: Callable[[], bool], bar) -> None:
    """Run actors and learner side by side until ``done()`` (see the module docstring)."""
    cfg, c, lc = tr.cfg, tr.counters, tr.cfg.learner
    if tr.actors is None:
        tr.actors = tr.make_actors()
    actors = tr.actors
    cpu0 = time.process_time()
    try:
        while not done():
            if c.update_debt < lc.max_updates_per_round:
                params = tr.act_params()
                for i in range(len(actors.inflight)):
                    while actors.inflight[i] < cfg.selfplay.rounds_ahead:
                        actors.submit(i, params)
            owes = c.update_debt >= 1.0 and tr.replay.num_decisions >= lc.min_replay_decisions
            restarts = actors.restarts
            for r in actors.poll(0.0 if owes else 0.5):
                tr.take_round(r, bar)
                if done():
                    break
            c.actor_restarts += actors.restarts - restarts
            if done():
                break
            if owes:
                c.update_debt -= 1.0
                tr.learn_one()
                if c.learner_steps - actors.version >= cfg.selfplay.weights_every_updates:
                    actors.publish(net_weights(tr.net), c.learner_steps)
            tr.after_progress(bar)
        while c.update_debt >= 1.0:  # the updates the last rounds owe (the run's replay ratio, exactly)
            c.update_debt -= 1.0
            tr.learn_one()
    finally:
        tr.cpu["learning"] += time.process_time() - cpu0


def owe_updates(counters, lc, replay_decisions: int, new_decisions: int) -> None:
    """Owed learner updates for ``new_decisions`` collected decisions (none before the warm-up)."""
    if replay_decisions >= lc.min_replay_decisions:
        counters.update_debt += lc.replay_ratio * new_decisions / lc.batch_size


def take_round(tr, r: RoundResult) -> None:
    """Hand one actor round to the learner: replay, counters, lag, CPU."""
    c = tr.counters
    for traj, ep in r.episodes:
        tr._on_trajectory(traj, ep)
    c.env_steps += r.env_steps
    c.decisions += r.decisions
    owe_updates(c, tr.cfg.learner, tr.replay.num_decisions, r.decisions)
    tr.lag.add(max(0, c.learner_steps - r.version))
    tr.cpu["planning"] += r.plan_cpu_s
    tr.cpu["simulation"] += r.sim_cpu_s


__all__ = ["RoundResult", "SelfPlayWorker", "ProcessActors", "TimedPool", "train_until", "net_weights",
           "actor_seed", "EpisodeResult", "Trajectory"]
