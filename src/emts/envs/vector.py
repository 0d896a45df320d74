"""N environments in N worker processes behind one batched interface.

MetaDrive allows one engine per process, so parallel simulation needs processes. Each worker
owns one env built by a picklable factory. Every request waits at most ``timeout_s``; a
worker that dies or hangs is killed, restarted from the factory and reported in
``failures``; the caller gets a result for that slot flagged ``info["worker_failure"]``
(the episode is cut: ``truncated=True``) and must reset it. The caller never hangs.

Actions per slot may be one action ``[2]`` (one env step) or a skill ``[T, 2]``
(see :func:`emts.envs.skill.execute_skill`).
"""

from __future__ import annotations

import multiprocessing as mp
import time
import traceback
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np

from emts.envs.scenarios import OBS_SHAPE


def _worker(conn, env_fn: Callable) -> None:
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    from emts.envs.skill import execute_skill

    env = None
    try:
        env = env_fn()
        conn.send(("ready", None))
        while True:
            cmd, arg = conn.recv()
            if cmd == "reset":
                obs, info = env.reset(seed=arg)
                conn.send(("ok", (obs, info)))
            elif cmd == "step":
                a = np.asarray(arg)
                if a.ndim == 2:
                    s = execute_skill(env, a)
                    conn.send(("ok", (s.obs, s.reward, s.terminated, s.truncated, s.info)))
                else:
                    conn.send(("ok", env.step(a)))
            elif cmd == "call":
                fn, args = arg
                conn.send(("ok", fn(env, *args)))
            elif cmd == "close":
                break
    except (EOFError, KeyboardInterrupt, BrokenPipeError):
        pass
    except Exception:  # report, then die: the parent restarts us
        try:
            conn.send(("error", traceback.format_exc()))
        except Exception:
            pass
    finally:
        if env is not None:
            try:
                env.close()
            except Exception:
                pass


@dataclass
class WorkerFailure:
    index: int
    reason: str  # "died", "timeout" or "error: ..." (last traceback line)
    time: float


class WorkerError(RuntimeError):
    pass


class ProcessVectorEnv:
    """``num_envs`` copies of ``env_fn()`` in worker processes."""

    def __init__(self, env_fn: Callable[[], Any], num_envs: int, timeout_s: float = 120.0,
                 start_timeout_s: float = 180.0, context: str = "spawn"):
        self.env_fn = env_fn
        self.num_envs = num_envs
        self.timeout_s = timeout_s
        self.start_timeout_s = start_timeout_s
        self._ctx = mp.get_context(context)
        self.failures: list[WorkerFailure] = []
        self._procs: list = [None] * num_envs
        self._conns: list = [None] * num_envs
        for i in range(num_envs):
            self._start(i, wait=False)
        for i in range(num_envs):
            self._wait_ready(i)

    # -- worker lifecycle -----------------------------------------------------------------
    def _start(self, i: int, wait: bool = True) -> None:
        parent, child = self._ctx.Pipe()
        p = self._ctx.Process(target=_worker, args=(child, self.env_fn), daemon=True)
        p.start()
        child.close()
        self._procs[i], self._conns[i] = p, parent
        if wait:
            self._wait_ready(i)

    def _wait_ready(self, i: int) -> None:
        status, payload = self._recv(i, self.start_timeout_s)
        if status != "ready":
            raise WorkerError(f"worker {i} failed to start: {payload}")

    def _kill(self, i: int) -> None:
        p = self._procs[i]
        if p is not None and p.is_alive():
            p.kill()
        if p is not None:
            p.join(timeout=5)
        try:
            self._conns[i].close()
        except Exception:
            pass

    def _recv(self, i: int, timeout: float) -> tuple[str, Any]:
        conn, proc = self._conns[i], self._procs[i]
        deadline = time.monotonic() + timeout
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return "timeout", f"no answer within {timeout:.0f} s"
            try:
                if conn.poll(min(remaining, 0.5)):
                    return conn.recv()
            except (EOFError, OSError):
                return "died", f"exit code {proc.exitcode}"
            if not proc.is_alive() and not conn.poll(0):
                return "died", f"exit code {proc.exitcode}"

    def _restart(self, i: int, reason: str) -> None:
        self.failures.append(WorkerFailure(i, reason, time.time()))
        self._kill(i)
        self._start(i)

    def _request(self, indices: Sequence[int], cmd: str, args: Sequence[Any]) -> list[tuple[bool, Any]]:
        """Send to all, then collect; failed slots are restarted and returned as (False, reason)."""
        sent = []
        for i, a in zip(indices, args):
            try:
                self._conns[i].send((cmd, a))
                sent.append((i, True))
            except (BrokenPipeError, OSError):
                sent.append((i, False))
        out = []
        for i, ok in sent:
            status, payload = self._recv(i, self.timeout_s) if ok else ("died", "pipe closed")
            if status == "ok":
                out.append((True, payload))
            else:
                reason = status if status != "error" else "error: " + payload.strip().splitlines()[-1]
                self._restart(i, reason)
                out.append((False, reason))
        return out

    # -- batched API ----------------------------------------------------------------------
    def reset(self, seeds: Sequence[int], indices: Sequence[int] | None = None) -> tuple[np.ndarray, list[dict]]:
        """Reset ``indices`` (default: all) with ``seeds``; returns obs [n, 5, 84, 84] and infos."""
        indices = list(range(self.num_envs)) if indices is None else list(indices)
        results = self._request(indices, "reset", list(seeds))
        obs, infos = [], []
        for (ok, payload), seed, i in zip(results, seeds, indices):
            if not ok:  # a fresh worker gets one more try; a second failure is an error
                (ok, payload), = self._request([i], "reset", [seed])
                if not ok:
                    raise WorkerError(f"worker {i} failed twice resetting seed {seed}: {payload}")
            obs.append(payload[0])
            infos.append(payload[1])
        return np.stack(obs), infos

    def step(self, actions: np.ndarray):
        """Step every env with ``actions`` [N, 2] (one step) or [N, T, 2] (one skill each)."""
        results = self._request(range(self.num_envs), "step", list(np.asarray(actions)))
        obs = np.zeros((self.num_envs, *OBS_SHAPE), np.uint8)
        rew = np.zeros(self.num_envs)
        term = np.zeros(self.num_envs, bool)
        trunc = np.zeros(self.num_envs, bool)
        infos: list[dict] = []
        for i, (ok, payload) in enumerate(results):
            if ok:
                obs[i], rew[i], term[i], trunc[i], info = payload
            else:
                trunc[i], info = True, {"worker_failure": payload}
            infos.append(info)
        return obs, rew, term, trunc, infos

    def call(self, fn: Callable, args_per_env: Sequence[tuple], indices: Sequence[int] | None = None) -> list[tuple[bool, Any]]:
        """Run picklable ``fn(env, *args)`` inside workers; returns (ok, result or failure reason)."""
        indices = list(range(self.num_envs)) if indices is None else list(indices)
        return self._request(indices, "call", [(fn, tuple(a)) for a in args_per_env])

    def map_unordered(self, fn: Callable, args_list: Sequence[tuple], retries: int = 1,
                      task_timeout_s: float | None = None):
        """Run ``fn(env, *args)`` for every args tuple on whichever worker is free.

        Yields ``(position, ok, result_or_reason)`` as tasks finish. A task whose worker dies
        or hangs is retried ``retries`` times on the restarted worker, then reported failed.
        A task (often a whole episode) may run ``task_timeout_s`` (default: ``timeout_s``, at
        least 30 minutes: a paper-protocol episode of 2,000 steps takes minutes on a loaded machine).
        """
        task_timeout = task_timeout_s if task_timeout_s is not None else max(self.timeout_s, 1800.0)
        pending = list(enumerate(args_list))[::-1]
        attempts = {k: 0 for k in range(len(args_list))}
        busy: dict[int, tuple[int, float]] = {}  # worker -> (task position, deadline)

        def dispatch(i: int) -> None:
            k, args = pending.pop()
            self._conns[i].send(("call", (fn, tuple(args))))
            busy[i] = (k, time.monotonic() + task_timeout)

        for i in range(self.num_envs):
            if pending:
                dispatch(i)
        while busy:
            for i in list(busy):
                k, deadline = busy[i]
                status = None
                try:
                    if self._conns[i].poll(0.01):
                        status, payload = self._conns[i].recv()
                except (EOFError, OSError):
                    status, payload = "died", "pipe closed"
                if status is None:
                    if not self._procs[i].is_alive():
                        status, payload = "died", f"exit code {self._procs[i].exitcode}"
                    elif time.monotonic() > deadline:
                        status, payload = "timeout", f"no answer within {task_timeout:.0f} s"
                    else:
                        continue
                del busy[i]
                if status == "ok":
                    yield k, True, payload
                else:
                    reason = status if status != "error" else "error: " + payload.strip().splitlines()[-1]
                    self._restart(i, reason)
                    attempts[k] += 1
                    if attempts[k] <= retries:
                        pending.append((k, args_list[k]))
                    else:
                        yield k, False, reason
                if pending:
                    dispatch(i)

    def close(self) -> None:
        for i in range(self.num_envs):
            try:
                self._conns[i].send(("close", None))
            except Exception:
                pass
        for i in range(self.num_envs):
            p = self._procs[i]
            if p is not None:
                p.join(timeout=10)
            self._kill(i)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
