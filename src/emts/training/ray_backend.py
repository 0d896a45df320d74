"""``--backend ray``: the self-play actors of :mod:`emts.training.parallel` as Ray actors.

Each actor is a Ray actor (``max_restarts=-1``) holding one :class:`~emts.training.parallel.SelfPlayWorker`;
the learner stays in the driver process. Weights go through the object store: one
``ray.put`` per publish, every actor's next round carries the reference (wrapped in a list so
Ray does not fetch it for an actor that already holds that version). An actor whose process
dies fails its pending rounds with a Ray actor error: the restart is counted once, Ray starts
the actor again (with its constructor arguments), and the learner asks it for rounds again.

Without ``ray.address`` a local Ray starts (and stops with the run); with one the run joins
that cluster (``ray start --head`` on one machine, ``ray start --address HOST:PORT`` on the
others; see docs/training.md).
"""

from __future__ import annotations

import os
import sys
import time
from typing import Callable

from emts.errors import UserError


class _RayActor:
    """The body of a Ray self-play actor."""

    def __init__(self, cfg_dict: dict, index: int, seed: int):
        import warnings

        import ray

        from emts.training.parallel import SelfPlayWorker

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            restarted = ray.get_runtime_context().was_current_actor_reconstructed
        if restarted:
            seed = (seed + 7919 * os.getpid()) % (2**32)  # a restarted actor draws new episodes
        # no weights here: constructor arguments in the object store may be gone when Ray restarts
        # the actor; its first round brings them (version -1 never matches)
        self.worker = SelfPlayWorker(cfg_dict, index, seed)

    def pid(self) -> int:
        return os.getpid()

    def collect(self, params, version: int, weights_box: list):
        import ray

        if version != self.worker.version:
            self.worker.load_weights(ray.get(weights_box[0]), version)
        return self.worker.collect(params)

    def close(self) -> None:
        self.worker.close()


class RayActors:
    """``ray.actors`` Ray actors; the same interface as :class:`~emts.training.parallel.ProcessActors`."""

    name = "ray"

    def __init__(self, cfg_dict: dict, ray_cfg, seed_of: Callable[[int, int], int], weights: dict, version: int,
                 on_pids: Callable[[list[int]], None] | None = None):
        try:
            import ray
        except ImportError:
            raise UserError("--backend ray needs Ray: pip install 'ray==2.60.0'") from None
        self.ray = ray
        self.started_ray = False
        if not ray.is_initialized():
            kw = dict(include_dashboard=False, logging_level="warning", log_to_driver=True,
                      configure_logging=True)
            try:
                if ray_cfg.address:
                    ray.init(address=ray_cfg.address, **kw)
                else:
                    ray.init(num_cpus=max(int(ray_cfg.actors * ray_cfg.actor_cpus + 0.999), os.cpu_count() or 1), **kw)
                    self.started_ray = True
            except ConnectionError as e:
                raise UserError(f"cannot join the Ray cluster at {ray_cfg.address}: {e}") from None
        self.n, self.on_pids = ray_cfg.actors, on_pids
        self.version = version
        self._weights_ref = ray.put(weights)
        remote = ray.remote(max_restarts=-1, max_task_retries=0, num_cpus=ray_cfg.actor_cpus)(_RayActor)
        self.handles = [remote.remote(cfg_dict, i, seed_of(i, 0)) for i in range(self.n)]
        self.inflight = [0] * self.n
        self.generation = [0] * self.n  # bumped by each counted death
        self.pending: dict = {}  # ObjectRef -> (actor, generation)
        self.restarts = 0
        self._pids = ray.get([h.pid.remote() for h in self.handles], timeout=600)
        self._report_pids()

    def _report_pids(self) -> None:
        if self.on_pids is not None:
            self.on_pids(list(self._pids))

    def pids(self) -> list[int]:
        return list(self._pids)

    def submit(self, i: int, params) -> None:
        ref = self.handles[i].collect.remote(params, self.version, [self._weights_ref])
        self.pending[ref] = (i, self.generation[i])
        self.inflight[i] += 1

    def publish(self, weights: dict, version: int) -> None:
        self._weights_ref = self.ray.put(weights)
        self.version = version

    def poll(self, timeout: float) -> list:
        ray = self.ray
        out = []
        if not self.pending:
            time.sleep(min(timeout, 0.05))
            return out
        ready, _ = ray.wait(list(self.pending), num_returns=1, timeout=timeout)
        if ready:
            ready, _ = ray.wait(list(self.pending), num_returns=len(self.pending), timeout=0)
        for ref in ready:
            i, gen = self.pending.pop(ref)
            self.inflight[i] -= 1
            try:
                r = ray.get(ref)
                out.append(r)
                if r.pid and r.pid != self._pids[i]:  # a restarted actor: new process
                    self._pids[i] = r.pid
                    self._report_pids()
            except ray.exceptions.RayActorError as e:
                if gen == self.generation[i]:
                    self.generation[i] += 1
                    self.restarts += 1
                    sys.stderr.write(f"emts: self-play actor {i} died ({type(e).__name__}); Ray restarts it "
                                     f"(restart {self.restarts})\n")
            except ray.exceptions.RayTaskError as e:
                from emts.training.parallel import ActorError

                raise ActorError(f"self-play actor {i} failed:\n{e}") from None
        return out

    def _refresh_pid(self, i: int) -> None:
        try:
            self._pids[i] = self.ray.get(self.handles[i].pid.remote(), timeout=300)
        except Exception:
            return
        self._report_pids()

    def close(self) -> None:
        ray = self.ray
        try:
            ray.get([h.close.remote() for h in self.handles], timeout=30)
        except Exception:
            pass
        for h in self.handles:
            try:
                ray.kill(h)
            except Exception:
                pass
        if self.started_ray:
            ray.shutdown()
