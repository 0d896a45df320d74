"""Self-play beside the learner (emts.training.parallel, emts.training.ray_backend): the toy task
learns on each backend, a SIGKILLed actor is restarted and counted, a dead learner leaves a
checkpoint and no actors behind, a real local Ray cluster survives an actor kill, `emts bench
train` reports the configured learner updates, MetaDrive smoke runs."""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from emts.config import from_dict
from emts.training.config import TrainConfig
from emts.training.presets import merge, preset_for

from cli_helpers import EMTS

RAY = Path(sys.executable).with_name("ray")


def toy_config(**over) -> TrainConfig:
    return from_dict(TrainConfig, merge(merge(preset_for("emts", "toy"), {"algo": "emts", "scenario": "toy",
                                                                          "log": {"progress": False}}), over))


def _latest_state(run: Path) -> dict | None:
    ptr = run / "checkpoints" / "latest.json"
    if not ptr.is_file():
        return None
    name = json.loads(ptr.read_text())["name"]
    return json.loads((run / "checkpoints" / name / "state.json").read_text())


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is dead
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


def _wait_for(pred, timeout: float, proc=None, what: str = ""):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got = pred()
        if got:
            return got
        if proc is not None and proc.poll() is not None:
            pytest.fail(f"training ended before {what}: {proc.stderr.read().decode()[-3000:]}")
        time.sleep(0.1)
    pytest.fail(f"timed out waiting for {what}")


def _train_rows(run: Path) -> list[dict]:
    with (run / "train.csv").open() as f:
        return list(csv.DictReader(f))


def _learned(evals: list[dict]) -> bool:
    """Greedy success from below 0.5 to 0.9 or more (29 of 32 episodes), and still 0.85 at the end.
    Actors in other processes make a run's episodes depend on timing (not bit-reproducible, unlike
    --backend serial): on a loaded machine the learner sees fewer fresh decisions per update and a
    run may end one or two episodes short of 1.0 (seen: 0.28 -> 0.97 with the test suite beside
    another training run)."""
    rates = [e["success_rate"] for e in evals]
    return rates[0] < 0.5 and max(rates) >= 0.9 and rates[-1] >= 0.85


def test_toy_task_learns_with_the_process_backend(tmp_path):
    """EMTS on the toy task with the default backend (actors in their own processes, the learner
    here): greedy success from < 0.5 (untrained, expert-guided) to >= 0.9 within 20 000 env steps,
    the evaluation logs (one row per evaluation, one per episode, their means the rates), the
    configured replay ratio honoured, policy lag logged and bounded."""
    from emts.training.trainer import train

    cfg = toy_config(backend="process")
    res = train(cfg, tmp_path / "run")
    assert _learned(res.evals), res.evals
    assert res.evals[0]["env_steps"] == 0 and res.evals[-1]["env_steps"] >= 20000
    assert max(e["mean_return"] for e in res.evals) >= 13.0, res.evals  # the good policy earns 15
    assert (tmp_path / "run" / "curve.png").stat().st_size > 1000
    rows = (tmp_path / "run" / "eval.csv").read_text().splitlines()
    assert rows[0].startswith("env_steps,") and len(rows) == len(res.evals) + 1
    with (tmp_path / "run" / "eval_episodes.csv").open() as f:
        eps = list(csv.DictReader(f))
    for ev in res.evals:
        mine = [e for e in eps if int(e["env_steps"]) == ev["env_steps"]]
        assert sorted(int(e["seed"]) for e in mine) == list(range(1_000_000, 1_000_000 + ev["episodes"]))
        assert np.mean([e["success"] == "True" for e in mine]) == pytest.approx(ev["success_rate"])
        assert np.mean([float(e["route_completion"]) for e in mine]) == pytest.approx(ev["completion_rate"], rel=1e-4)
    c = res.counters
    lc = cfg.learner
    # every decision after the warm-up owes ratio / batch updates; the learner may trail by the bound only
    owed = lc.replay_ratio * (c.decisions - lc.min_replay_decisions) / lc.batch_size
    assert owed - lc.max_updates_per_round - 40 <= c.learner_steps <= owed + 1, (c, owed)
    rows = _train_rows(tmp_path / "run")
    lags = [float(r["policy_lag"]) for r in rows if r["policy_lag"] != ""]
    assert lags and max(lags) > 0
    # rounds_ahead rounds queued + the refresh interval + updates owed: the most an actor can trail
    bound = cfg.selfplay.weights_every_updates + lc.max_updates_per_round + 2 * lc.replay_ratio * 16 * 3 / lc.batch_size
    assert max(float(r["policy_lag_max"]) for r in rows) <= bound
    info = json.loads((tmp_path / "run" / "run_info.json").read_text())
    assert info["backend"] == "process" and info["actor_restarts"] == 0


def test_process_actor_sigkill_is_restarted_and_counted(tmp_path):
    run = tmp_path / "run"
    p = subprocess.Popen([*EMTS, "train", "--scenario", "toy", "--out", str(run), "--env-steps", "6000",
                          "--backend", "process", "--eval.every_env_steps", "100000", "--eval.episodes", "4",
                          "--checkpoint.every_env_steps", "1000", "--log.every_decisions", "50",
                          "--log.progress", "false"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         env=dict(os.environ, PYTHONUNBUFFERED="1"))
    try:
        _wait_for(lambda: (_latest_state(run) or {}).get("counters", {}).get("env_steps", 0) >= 1000, 300, p,
                  "1000 env steps")
        pid = json.loads((run / "actors.json").read_text())["pids"][0]
        os.kill(pid, signal.SIGKILL)
        out, err = p.communicate(timeout=400)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    assert p.returncode == 0, err.decode()[-3000:]
    assert b"restarting it" in err
    st = _latest_state(run)
    assert st["counters"]["actor_restarts"] == 1 and st["counters"]["env_steps"] >= 6000
    assert st["counters"]["learner_steps"] > 0
    new_pid = json.loads((run / "actors.json").read_text())["pids"][0]
    assert new_pid != pid
    assert json.loads((run / "run_info.json").read_text())["actor_restarts"] == 1
    rows = _train_rows(run)
    assert int(rows[-1]["actor_restarts"]) == 1
    steps = [int(float(r["env_steps"])) for r in rows]
    assert steps == sorted(steps)  # the counter went on, it did not restart


def test_dead_learner_leaves_a_checkpoint_and_its_actors_exit(tmp_path):
    """SIGKILL the learner (the trainer process): its actor processes exit by themselves and
    the run resumes from its last checkpoint with the process backend."""
    run = tmp_path / "run"
    p = subprocess.Popen([*EMTS, "train", "--scenario", "toy", "--out", str(run), "--env-steps", "40000",
                          "--eval.every_env_steps", "100000", "--eval.episodes", "4", "--checkpoint.every_env_steps",
                          "700", "--log.progress", "false"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        _wait_for(lambda: (_latest_state(run) or {}).get("counters", {}).get("learner_steps", 0) > 0, 300, p,
                  "a checkpoint with learner steps")
        pids = json.loads((run / "actors.json").read_text())["pids"]
        os.kill(p.pid, signal.SIGKILL)
        p.wait(10)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        p.stderr.close()
    _wait_for(lambda: not any(_alive(q) for q in pids), 30, what="the actors to exit")
    c = _latest_state(run)["counters"]
    from emts.training.trainer import resume

    res = resume(run, env_steps=c["env_steps"] + 800)
    assert res.counters.env_steps >= c["env_steps"] + 800 and res.counters.sessions == c["sessions"] + 1
    assert res.counters.learner_steps > c["learner_steps"]


@pytest.mark.parametrize("backend", ["serial", "process"])
def test_bench_train_does_the_configured_updates(backend):
    r = subprocess.run([*EMTS, "bench", "train", "--scenario", "toy", "--steps", "1500", "--backend", backend,
                        "--json"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout)
    assert out["backend"] == backend and out["steps"] >= 1500
    up = out["learner_updates"]
    assert up["configured"] > 0 and abs(up["done"] - up["configured"]) <= 1.0, up
    assert set(out["cpu_s"]) == {"simulation", "planning", "learning"} and out["cpu_s"]["learning"] > 0
    assert out["parallel_efficiency"] == pytest.approx(out["cpu_s_total"] / out["cores"] / out["wall_s"], rel=0.02)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def ray_cluster():
    """A real single-node Ray cluster (`ray start --head --block` on 127.0.0.1, in its own
    process group so teardown stops exactly it, not other Ray clusters on the machine)."""
    pytest.importorskip("ray")
    import tempfile

    port = _free_port()
    tmp = tempfile.mkdtemp(prefix="emtsray", dir="/tmp")  # AF_UNIX socket paths must stay short
    # token authentication (on by default in Ray 2.60) guards clusters reachable by others; this one
    # listens on 127.0.0.1 only
    env = dict(os.environ, RAY_USAGE_STATS_ENABLED="0", RAY_AUTH_MODE="disabled")
    head = subprocess.Popen([str(RAY), "start", "--head", "--block", "--node-ip-address", "127.0.0.1", "--port",
                             str(port), "--num-cpus", "2", "--include-dashboard", "false", "--disable-usage-stats",
                             "--temp-dir", tmp], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env,
                            start_new_session=True)
    try:
        def up():
            with socket.socket() as s:
                return s.connect_ex(("127.0.0.1", port)) == 0

        deadline = time.monotonic() + 120
        while not up():
            assert head.poll() is None and time.monotonic() < deadline, "ray start --head failed"
            time.sleep(0.2)
        yield f"127.0.0.1:{port}", env
    finally:
        for sig in (signal.SIGTERM, signal.SIGKILL):
            try:
                os.killpg(head.pid, sig)
            except ProcessLookupError:
                break
            try:
                head.wait(5)
                break
            except subprocess.TimeoutExpired:
                pass
        shutil.rmtree(tmp, ignore_errors=True)


def test_ray_cluster_two_actors_learn_the_toy_task_through_an_actor_kill(tmp_path, ray_cluster):
    """`ray start --head`, then `emts train --backend ray --ray.address`: two Ray actors train the
    toy task (greedy success from < 0.5 to 1.0); one actor's process is SIGKILLed mid-run; the run
    finishes with the restart counted and its env-step counter intact. 24 000 env steps: Ray runs
    depend on timing, and at 16 000 some end just short of 0.85."""
    address, env = ray_cluster
    run = tmp_path / "run"
    p = subprocess.Popen([*EMTS, "train", "--scenario", "toy", "--out", str(run), "--backend", "ray",
                          "--ray.address", address, "--ray.actors", "2", "--selfplay.workers", "8", "--env-steps", "24000",
                          "--checkpoint.every_env_steps", "2000", "--log.every_decisions", "50",
                          "--log.progress", "false"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         env=dict(env, PYTHONUNBUFFERED="1"))
    try:
        st = _wait_for(lambda: (_latest_state(run) or {}).get("counters", {}).get("env_steps", 0) >= 4000
                       and _latest_state(run), 150, p, "4000 env steps")
        before = st["counters"]["env_steps"]
        pid = json.loads((run / "actors.json").read_text())["pids"][1]
        os.kill(pid, signal.SIGKILL)
        out, err = p.communicate(timeout=240)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    assert p.returncode == 0, err.decode()[-3000:]
    st = _latest_state(run)
    c = st["counters"]
    assert c["actor_restarts"] >= 1 and c["env_steps"] >= 24000 and c["env_steps"] > before
    assert json.loads((run / "actors.json").read_text())["pids"][1] != pid
    evals = st["evals"]
    assert _learned(evals), [(e["env_steps"], e["success_rate"]) for e in evals]
    rows = _train_rows(run)
    steps = [int(float(r["env_steps"])) for r in rows]
    assert steps == sorted(steps) and int(rows[-1]["actor_restarts"]) >= 1


@pytest.mark.slow
def test_toy_task_learns_with_a_local_ray(tmp_path):
    """No --ray.address: a local Ray starts and stops with the run."""
    pytest.importorskip("ray")
    from emts.training.trainer import train

    res = train(toy_config(backend="ray"), tmp_path / "run")
    assert _learned(res.evals), res.evals


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["serial", "ray"])
def test_metadrive_highway_smoke_run_on_each_backend(tmp_path, backend):
    """The process backend's MetaDrive smoke run is tests/test_training_run.py's (the default); the
    serial and Ray ones are in the slow set: their MetaDrive workers are the process backend's
    envs, and the Ray loop is tested on a real local cluster with the toy task (an actor killed
    and restarted, test_ray_cluster_two_actors_learn_the_toy_task_through_an_actor_kill)."""
    if backend == "ray":
        pytest.importorskip("ray")
    run = tmp_path / "hw"
    r = subprocess.run([*EMTS, "train", "--scenario", "highway", "--env-steps", "120", "--out", str(run),
                        "--backend", backend, "--ray.actors", "1", "--selfplay.workers", "2", "--eval.episodes", "1",
                        "--eval.workers", "1", "--env.time_limit", "60", "--search.num_simulations", "20",
                        "--learner.min_replay_decisions", "4", "--learner.batch_size", "8", "--log.progress", "false"],
                       capture_output=True, text=True, timeout=400)
    assert r.returncode == 0, r.stderr[-3000:]
    st = _latest_state(run)
    assert st["counters"]["env_steps"] >= 120 and st["counters"]["learner_steps"] > 0
    assert st["config"]["backend"] == backend
