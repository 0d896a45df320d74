"""End-to-end training: learning on the toy task, baselines, SIGKILL + resume, NaN stop,
pickle-free checkpoints, a real MetaDrive smoke run, CLI errors and the planning bench."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from emts.config import from_dict
from emts.errors import UserError
from emts.training.config import TrainConfig
from emts.training.presets import merge, preset_for

from cli_helpers import EMTS, run_cli, one_line_error


def toy_config(algo: str = "emts", **over) -> TrainConfig:
    return from_dict(TrainConfig, merge(merge(preset_for(algo, "toy"), {"algo": algo, "scenario": "toy",
                                                                        "log": {"progress": False}}), over))


def test_expert_children_keep_the_toy_task_solved_with_a_policy_std_floor(tmp_path):
    """The experts' latents as root children solve the toy task untrained (they are its good
    skills, up to each expert's offset), and learning keeps it solved when f's spread has a
    floor: without one (log_std_min -5) f fits the exact latents with a vanishing spread within a
    few dozen updates, its density then swamps the experts' in P_adj, and success fell from 1.0 to
    about 0.2 (docs/journal/2026-12-17-expert-children.md)."""
    from emts.training.trainer import train

    # the serial loop: self-play and updates in a fixed order, so the run is the same under any load
    # (beside the learner, how far self-play runs ahead of the updates depends on the machine)
    res = train(toy_config(env_steps=8000, experts={"expert_children": True}, network={"log_std_min": -1.5},
                           backend="serial"), tmp_path / "run")
    assert len(res.evals) >= 3 and res.evals[-1]["env_steps"] >= 8000
    assert min(e["success_rate"] for e in res.evals) >= 0.9, res.evals


@pytest.mark.parametrize("fraction", [0.0, 0.5])
def test_speed_input_action_embedding_and_random_children_end_to_end(tmp_path, fraction):
    """A toy run with a speed-aware, action-embedded network: the replay stores each decision's
    speed, the agent reloads and acts, and with temperature 0 the executed skill differs from the
    most visited child in about ``fraction * (K - 1) / K`` of the self-play decisions."""
    from emts.training.agent import load_trained_agent
    from emts.training.replay import load_trajectories
    from emts.training.trainer import train

    cfg = toy_config(env_steps=1500, temperature={"kind": "constant", "start": 0.0}, eval={"episodes": 2},
                     network={"speed_input": True, "action_embedding": 16}, selfplay={"random_child_fraction": fraction},
                     search={"exploration_fraction": 0.0})
    train(cfg, tmp_path / "run")
    data = [t.data for f in sorted((tmp_path / "run" / "replay").glob("chunk_*.npz")) for _, t in load_trajectories(f)[1]]
    speed = np.concatenate([d["speed"] for d in data])
    assert speed.min() >= 0.0 and speed.max() <= 10.0 and speed.std() > 0.5  # the toy car's m/s before each decision
    executed = np.concatenate([d["action"] for d in data])
    children = np.concatenate([d["children"] for d in data])
    visits = np.concatenate([d["visits"] for d in data])
    favourite = children[np.arange(len(visits)), visits.argmax(1)]
    off = np.any(executed != favourite, axis=1).mean()
    expected = fraction * (cfg.search.num_samples - 1) / cfg.search.num_samples
    assert abs(off - expected) < 0.12, (off, expected)
    agent = load_trained_agent(tmp_path / "run")
    assert agent.actor.net.config.speed_input and agent.act(np.zeros((1, 8, 8), np.uint8), None).shape == (10, 2)


def test_progress_input_end_to_end(tmp_path):
    """A toy run with a time-aware network: every stored decision carries the clock the env
    reported before it (1 at the start, falling by steps / time limit per skill) and the route
    left (1 at the start); the reloaded agent reads both from a live env."""
    from emts.training.agent import current_progress, load_trained_agent
    from emts.training.replay import load_trajectories
    from emts.training.toy import ToyLaneEnv
    from emts.training.trainer import train

    cfg = toy_config(env_steps=1000, eval={"episodes": 2}, network={"progress_input": True})
    train(cfg, tmp_path / "run")
    data = [t.data for f in sorted((tmp_path / "run" / "replay").glob("chunk_*.npz")) for _, t in load_trajectories(f)[1]]
    assert len(data) >= 3
    limit = cfg.toy.time_limit
    for d in data:
        clock, route_left = d["progress"][:, 0], d["progress"][:, 1]
        assert clock[0] == 1.0 and route_left[0] == 1.0
        np.testing.assert_allclose(clock[1:], 1.0 - np.cumsum(d["steps"][:-1]) / limit, atol=1e-6)
        assert ((route_left >= 0.0) & (route_left <= 1.0)).all()
    agent = load_trained_agent(tmp_path / "run")
    env = ToyLaneEnv(cfg.toy)
    obs, _ = env.reset(seed=3)
    env.step(np.array([1.0, 0.0]))
    np.testing.assert_allclose(current_progress(env), [1.0 - 1 / limit, 1.0 - env.state[3] / cfg.toy.goal_m], atol=1e-6)
    assert agent.actor.net.config.progress_input and agent.act(env._obs(), env).shape == (10, 2)
    with pytest.raises(UserError, match="progress_info"):  # an env without a clock: said, not guessed
        agent.act(env._obs(), None)


@pytest.mark.parametrize("algo", ["muzero", "smz-discrete", "smz-continuous"])
def test_baselines_train_on_the_toy_task(tmp_path, algo):
    from emts.training.agent import load_trained_agent
    from emts.training.toy import ToyLaneEnv
    from emts.evaluation.evaluate import run_episode
    from emts.training.trainer import train

    cfg = toy_config(algo, env_steps=400, search={"num_simulations": 8}, eval={"episodes": 4, "every_env_steps": 400},
                     selfplay={"workers": 4}, learner={"min_replay_decisions": 32})
    res = train(cfg, tmp_path / "run")
    assert res.counters.env_steps >= 400 and res.counters.learner_steps > 0 and len(res.evals) >= 2
    agent = load_trained_agent(tmp_path / "run")
    r = run_episode(ToyLaneEnv(), agent, 5)
    assert r.decisions == r.steps  # per-step actions


def test_the_trainer_keeps_the_network_of_its_best_evaluation(tmp_path, monkeypatch):
    """RUN/best/ holds the checkpoint taken right after the best evaluation (success, then
    completion, then the later one), whatever came after it: the trainer writes it itself, so no
    evaluation is missed between two looks of a watcher (a 1-s poll once missed a toy cell's best).
    The evaluations are real, their success rates scripted, so that the run goes on past its best
    whatever the toy agent learns (a real curve peaked at the last evaluation in one CI run)."""
    import emts.training.trainer as trainer_module
    from emts.networks.muzero import MuZeroNet
    from emts.training.best import BEST_DIR, eval_key
    from emts.training.trainer import train

    scripted = iter([0.0, 0.5, 0.75, 0.25, 0.5, 0.25, 0.0, 0.25, 0.5, 0.25])
    real_evaluate = trainer_module.evaluate_greedy

    def evaluate_with_scripted_success(*args, **kwargs):
        return {**real_evaluate(*args, **kwargs), "success_rate": next(scripted)}

    monkeypatch.setattr(trainer_module, "evaluate_greedy", evaluate_with_scripted_success)
    res = train(toy_config(env_steps=2400, eval={"episodes": 4, "every_env_steps": 400},
                           checkpoint={"every_env_steps": 100, "keep": 100}, backend="serial"), tmp_path / "run")
    assert 6 <= len(res.evals) <= 10
    best = max(res.evals, key=eval_key)
    assert best is res.evals[2] and best["success_rate"] == 0.75
    kept = json.loads((tmp_path / "run" / BEST_DIR / "state.json").read_text())
    assert kept["evals"] == [json.loads(json.dumps(best))] and kept["counters"]["env_steps"] == best["env_steps"]
    source = tmp_path / "run" / "checkpoints" / kept["checkpoint"]
    assert json.loads((source / "state.json").read_text())["counters"]["env_steps"] == best["env_steps"]
    assert (tmp_path / "run" / BEST_DIR / "model.safetensors").read_bytes() == (source / "model.safetensors").read_bytes()
    MuZeroNet.load(tmp_path / "run" / BEST_DIR / "model.safetensors")


def _latest_state(run: Path) -> dict | None:
    ptr = run / "checkpoints" / "latest.json"
    if not ptr.is_file():
        return None
    name = json.loads(ptr.read_text())["name"]
    return json.loads((run / "checkpoints" / name / "state.json").read_text())


def test_resume_after_sigkill_keeps_counters_replay_and_schedules(tmp_path):
    run = tmp_path / "run"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    p = subprocess.Popen([*EMTS, "train", "--scenario", "toy", "--out", str(run), "--env-steps", "40000",
                          "--checkpoint.every_env_steps", "700", "--eval.every_env_steps", "100000",
                          "--eval.episodes", "8", "--log.progress", "false"],
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            st = _latest_state(run)
            if st is not None and st["counters"]["env_steps"] >= 2000 and st["counters"]["learner_steps"] > 0:
                break
            assert p.poll() is None, p.stderr.read().decode()
            time.sleep(0.2)
        else:
            pytest.fail("no checkpoint after 2000 env steps")
        time.sleep(0.3)
        os.kill(p.pid, signal.SIGKILL)
        p.wait(10)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        p.stderr.close()
    assert p.returncode == -signal.SIGKILL
    st = _latest_state(run)
    c = st["counters"]

    from emts.training.trainer import Trainer

    tr = Trainer.resume(run)
    try:
        assert tr.counters.to_json() == c
        assert tr.replay.num_trajectories > 0
        assert tr.replay.next_id == st["replay"]["next_id"]
        assert tr.replay.oldest_id == st["replay"]["oldest_id"]
        assert tr.schedule_values() == pytest.approx(st["schedules"])
        assert tr.actor.rng.bit_generator.state == st["rng"]["actor"]
        assert tr.learner.steps == c["learner_steps"]
        opt_steps = {int(s["step"]) for s in tr.learner.optimizer.state_dict()["state"].values()}
        assert opt_steps == {c["learner_steps"]}
    finally:
        tr.close()

    target = c["env_steps"] + 1500
    r = run_cli("train", "--resume", str(run), "--env-steps", str(target), "--log.progress", "false")
    assert r.returncode == 0, r.stderr
    st2 = _latest_state(run)
    c2 = st2["counters"]
    assert c2["env_steps"] >= target and c2["sessions"] == c["sessions"] + 1
    assert json.loads((run / "config.json").read_text())["env_steps"] == target  # the budget it trained to
    assert c2["learner_steps"] > c["learner_steps"] and c2["episodes"] > c["episodes"]
    assert st2["replay"]["next_id"] > st["replay"]["next_id"]
    steps = [float(line.split(",")[0]) for line in (run / "eval.csv").read_text().splitlines()[1:]]
    assert steps == sorted(set(steps)) and steps[0] == 0 and steps[-1] == c2["env_steps"]
    train_steps = [float(line.split(",")[0]) for line in (run / "train.csv").read_text().splitlines()[1:]]
    assert train_steps == sorted(train_steps)


def test_nan_loss_stops_with_one_line_and_keeps_the_last_good_checkpoint(tmp_path, monkeypatch, capsys):
    import torch

    import emts.training.learner as learner_mod
    from emts.cli import main
    from emts.training.agent import load_trained_agent

    real = learner_mod.unroll_loss
    calls = [0]

    def poisoned(*a, **kw):
        total, parts = real(*a, **kw)
        calls[0] += 1
        if calls[0] > 40:
            total = total * float("nan")
        return total, parts

    monkeypatch.setattr(learner_mod, "unroll_loss", poisoned)
    run = tmp_path / "run"
    rc = main(["train", "--scenario", "toy", "--out", str(run), "--env-steps", "20000", "--checkpoint.every_env_steps",
               "300", "--log.progress", "false"])
    err = capsys.readouterr().err
    assert rc == 4
    line = one_line_error(err)
    assert "became nan" in line and "learner step 41" in line and "last good checkpoint" in line
    st = _latest_state(run)
    assert 0 < st["counters"]["learner_steps"] <= 40
    agent = load_trained_agent(run)  # loads: the weights are finite
    assert all(bool(torch.isfinite(p).all()) for p in agent.actor.net.parameters())


def test_checkpoints_load_without_unpickling(tmp_path, monkeypatch):
    import pickle

    import torch

    from emts.training.agent import load_trained_agent
    from emts.training.trainer import Trainer, train

    train(toy_config(env_steps=600, eval={"episodes": 2}), tmp_path / "run")

    def forbidden(*a, **k):
        raise AssertionError("pickle used while loading a checkpoint")

    for mod, name in ((pickle, "load"), (pickle, "loads"), (pickle, "Unpickler"), (torch, "load")):
        monkeypatch.setattr(mod, name, forbidden)
    agent = load_trained_agent(tmp_path / "run")
    assert agent.act(np.zeros((1, 8, 8), np.uint8), None).shape == (10, 2)
    tr = Trainer.resume(tmp_path / "run")
    assert tr.counters.env_steps >= 600
    tr.close()


def test_metadrive_highway_smoke_run(tmp_path):
    """A real `emts train --algo emts --scenario highway` with a tiny budget, then `emts evaluate` of the run."""
    run = tmp_path / "hw"
    r = run_cli("train", "--algo", "emts", "--scenario", "highway", "--env-steps", "120", "--out", str(run),
                "--selfplay.workers", "2", "--eval.episodes", "1", "--eval.workers", "1", "--env.time_limit", "60",
                "--search.num_simulations", "20", "--learner.min_replay_decisions", "4", "--learner.batch_size", "8",
                "--log.progress", "false", timeout=400)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "trained" in r.stdout
    for f in ("eval.csv", "train.csv", "curve.png", "run_info.json", "config.json", "checkpoints/latest.json"):
        assert (run / f).is_file(), f
    st = _latest_state(run)
    assert st["counters"]["env_steps"] >= 120 and st["counters"]["learner_steps"] > 0
    info = json.loads((run / "run_info.json").read_text())
    assert info["config"]["scenario"] == "highway" and info["git_commit"]
    # the run evaluates, here with its search changed for the evaluation only (the baselines' smoke
    # runs evaluate theirs as trained)
    r = run_cli("evaluate", "--scenario", "highway", "--policy", str(run), "--episodes", "1", "--env.time_limit", "20",
                "--agent", "search.num_simulations=1", "--agent", "experts.prior_correction=sampled_muzero", "--json")
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout)
    assert out["episodes"] == 1 and 1 <= out["env_steps"] <= 20
    assert out["agent_overrides"] == ["search.num_simulations=1", "experts.prior_correction=sampled_muzero"]
    from emts.training.agent import load_trained_agent

    agent = load_trained_agent(run, {"search": {"num_simulations": 3}, "experts": {"primitive_children": 2}})
    assert agent.actor.settings.num_simulations == 3
    assert load_trained_agent(run).actor.settings.num_simulations == 20
    r = run_cli("evaluate", "--scenario", "highway", "--policy", str(run), "--episodes", "1", "--agent", "search.bogus=1")
    assert r.returncode != 0 and "search.bogus" in one_line_error(r.stderr)


@pytest.mark.parametrize("item, needle", [("nums=1", "SECTION.KEY=VALUE"), ("learner.lr=1", "SECTION.KEY=VALUE"),
                                          ("search.num_simulations", "SECTION.KEY=VALUE")])
def test_agent_override_items_are_checked(item, needle):
    from emts.errors import UserError
    from emts.training.agent import parse_agent_overrides

    assert parse_agent_overrides(["search.num_simulations=4", "experts.density_space=latent"]) == {
        "search": {"num_simulations": 4}, "experts": {"density_space": "latent"}}
    with pytest.raises(UserError, match=needle):
        parse_agent_overrides([item])


@pytest.mark.parametrize("args, needle", [
    (["train", "--scenario", "mountain"], "invalid choice"),
    (["train", "--scenario", "toy", "--learner.lr", "-1"], "learner.lr"),
    (["train", "--scenario", "toy", "--search.normalization", "bogus"], "search.normalization"),
    (["train", "--resume", "/no/such/run"], "not a directory"),
    (["train", "--algo", "efficient-imitate", "--scenario", "highway", "--imitation.data", "[/no/such/dir]"],
     "emts experts collect"),
])
def test_train_bad_input_is_one_line(args, needle, tmp_path, capsys):
    from emts.cli import main

    argv = [*args, "--out", str(tmp_path / "x")] if "--resume" not in args else list(args)
    if needle == "invalid choice":  # argparse's own usage error
        with pytest.raises(SystemExit):
            main(argv)
        assert needle in capsys.readouterr().err
        return
    assert main(argv) != 0
    assert needle in one_line_error(capsys.readouterr().err)


def test_bench_plan_json():
    r = run_cli("bench", "plan", "--batch", "2", "--simulations", "10", "--samples", "5", "--repeats", "3", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["batch"] == 2 and out["simulations"] == 10 and out["median_ms"] > 0
    assert out["root_simulations_per_second"] == pytest.approx(20 / (out["median_ms"] / 1e3), rel=1e-6)


def test_bench_plan_gumbel_root_json():
    r = run_cli("bench", "plan", "--batch", "2", "--simulations", "8", "--samples", "5", "--repeats", "3",
                "--root-selection", "gumbel", "--max-considered", "4", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["root_selection"] == "gumbel" and out["simulations"] == 8


@pytest.mark.parametrize("args, needle", [(["--settings", "2by1"], "WORKERSxGROUPS"), (["--settings", "0x1"], "WORKERSxGROUPS"),
                                          (["--scenario", "toy"], "choose highway"), (["--episodes", "0"], "at least 1")])
def test_bench_eval_bad_input_is_one_line(args, needle, capsys):
    from emts.cli import main

    assert main(["bench", "eval", *args]) != 0
    assert needle in one_line_error(capsys.readouterr().err)


def test_worker_death_cuts_the_episode_and_collection_goes_on(tmp_path):
    from functools import partial

    import torch

    from emts.training import build
    from emts.training.actor import ActParams, Actor, search_settings
    from emts.training.replay import ReplayBuffer
    from emts.training.selfplay import Collector, ProcessEnvPool
    from emts.training.toy import CrashingToyEnv

    cfg = toy_config(search={"num_simulations": 4, "num_samples": 4})
    parts = build.build_parts(cfg)
    torch.manual_seed(0)
    actor = Actor(build.new_network(cfg, parts, 0), parts.adapter, search_settings(cfg, parts.adapter))
    spec = build.replay_spec(cfg, parts, 4)
    replay = ReplayBuffer(spec, 1000)
    got = []
    pool = ProcessEnvPool(partial(CrashingToyEnv, cfg.toy, 25, str(tmp_path / "crashed")), 2, timeout_s=60)
    seeds = iter(range(1000))
    try:
        col = Collector(pool, actor, spec, 1, lambda: next(seeds), lambda t, s: (replay.add(t), got.append((t, s))))
        params = ActParams(build.root_params(cfg, 0), 1.0, False)
        col.start(params)
        for _ in range(12):
            col.step_group(0, params)
    finally:
        pool.close()
    assert len(pool.failures) == 1 and pool.failures[0].reason == "died"
    failed = [(t, s) for t, s in got if s.worker_failure]
    assert len(failed) == 1
    t, s = failed[0]
    assert not t.terminal and 1 <= t.length <= 2  # decisions before the crash kept; the one in flight dropped
    assert len(got) > 1  # the restarted worker went on collecting


def test_sigterm_writes_a_checkpoint_before_stopping(tmp_path):
    run = tmp_path / "run"
    p = subprocess.Popen([*EMTS, "train", "--scenario", "toy", "--out", str(run), "--env-steps", "100000",
                          "--checkpoint.every_env_steps", "100000", "--eval.every_env_steps", "100000",
                          "--eval.episodes", "4", "--log.progress", "false"],
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            rows = (run / "train.csv").read_text().splitlines() if (run / "train.csv").is_file() else []
            if len(rows) >= 3:
                break
            assert p.poll() is None, p.stderr.read().decode()
            time.sleep(0.2)
        p.send_signal(signal.SIGTERM)
        p.wait(60)
        err = p.stderr.read().decode()
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        p.stderr.close()
    assert p.returncode == 130, err
    assert "writing a checkpoint" in err
    assert _latest_state(run)["counters"]["env_steps"] > 0  # beyond the step-0 checkpoint


@pytest.mark.parametrize("n_envs, n_seeds, groups", [(3, 4, 1), (4, 6, 1), (2, 2, 1), (4, 3, 1), (4, 6, 2), (3, 7, 2),
                                                     (2, 5, 3)])
def test_greedy_evaluation_runs_every_seed_once_when_envs_finish_together(n_envs, n_seeds, groups):
    """Envs whose episodes end on the same decision, with fewer seeds left than finished envs
    (the case that once crashed `make run`'s final evaluation), with and without pipelined groups."""
    from types import SimpleNamespace

    from emts.envs.toy import CountingEnv
    from emts.training.actor import ActParams
    from emts.training.evaluator import evaluate_greedy
    from emts.training.selfplay import LocalEnvPool

    class ConstantActor:
        def plan(self, obs, params):
            return SimpleNamespace(env_actions=np.zeros((len(obs.image), 2)))

    pool = LocalEnvPool([lambda: CountingEnv(length=3) for _ in range(n_envs)])
    seeds = list(range(100, 100 + n_seeds))
    episodes = []
    summary = evaluate_greedy(pool, ConstantActor(), seeds, ActParams(), episodes, groups=groups)
    assert summary["episodes"] == n_seeds and sorted(e["seed"] for e in episodes) == seeds
    assert summary["success_rate"] == 1.0 and summary["mean_episode_steps"] == 3.0


def test_pipelined_evaluation_plans_one_group_while_the_other_steps():
    """groups=2: the search plans for group 1 before group 0's step is received (the overlap),
    and every plan covers one group's envs only."""
    from types import SimpleNamespace

    from emts.envs.toy import CountingEnv
    from emts.training.actor import ActParams
    from emts.training.evaluator import evaluate_greedy
    from emts.training.selfplay import LocalEnvPool

    events = []

    class RecordingPool(LocalEnvPool):
        def send_step(self, indices, actions, next_seeds):
            events.append(("send", tuple(indices)))
            super().send_step(indices, actions, next_seeds)

        def recv_step(self, indices):
            events.append(("recv", tuple(indices)))
            return super().recv_step(indices)

    class RecordingActor:
        def plan(self, obs, params):
            events.append(("plan", len(obs.image)))
            return SimpleNamespace(env_actions=np.zeros((len(obs.image), 2)))

    pool = RecordingPool([lambda: CountingEnv(length=2) for _ in range(4)])
    evaluate_greedy(pool, RecordingActor(), list(range(4)), ActParams(), groups=2)
    assert events[:5] == [("plan", 2), ("send", (0, 2)), ("plan", 2), ("send", (1, 3)), ("recv", (0, 2))]
    assert {e[1] for e in events if e[0] == "send"} == {(0, 2), (1, 3)}


@pytest.mark.parametrize("algo", [pytest.param("muzero", marks=pytest.mark.slow),
                                  pytest.param("smz-discrete", marks=pytest.mark.slow),
                                  pytest.param("smz-continuous", marks=pytest.mark.slow), "efficient-imitate"])
def test_baseline_metadrive_highway_smoke_run(tmp_path, algo):
    """Each baseline trains through the real `emts train` on MetaDrive's highway (tiny budget; the
    imitation baseline on a one-episode demonstration set recorded here), and the run evaluates.
    The per-step baselines share the 2-d controls MetaDrive is driven with (muzero and smz-discrete
    through the 49 levels of ``DISCRETE_LEVELS``; their loops are trained on the toy task, whose
    actions are the same [throttle, steer]), so only efficient-imitate, which also records and
    reads demonstrations, runs on MetaDrive in the default set; the others are in the slow set."""
    run = tmp_path / algo
    extra = []
    if algo == "efficient-imitate":
        demos = tmp_path / "demos"
        r = run_cli("experts", "collect", "--expert", "expert-normal", "--scenario", "highway", "--episodes", "1",
                    "--workers", "1", "--out", str(demos), "--env.time_limit", "20", timeout=300)
        assert r.returncode == 0, r.stderr[-3000:]
        extra = ["--imitation.data", f"[{demos}]"]
    r = run_cli("train", "--algo", algo, "--scenario", "highway", "--env-steps", "80", "--out", str(run),
                "--selfplay.workers", "2", "--eval.episodes", "1", "--eval.workers", "1", "--env.time_limit", "20",
                "--search.num_simulations", "8", "--learner.min_replay_decisions", "20", "--learner.batch_size", "8",
                "--learner.replay_ratio", "2", "--log.progress", "false", *extra, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    st = _latest_state(run)
    assert st["config"]["algo"] == algo
    assert st["counters"]["env_steps"] >= 80 and st["counters"]["learner_steps"] > 0
    rows = (run / "eval.csv").read_text().strip().splitlines()
    assert len(rows) >= 3  # header, the untrained agent, the end of the run
    r = run_cli("evaluate", "--scenario", "highway", "--policy", str(run), "--episodes", "1", "--env.time_limit", "10",
                "--json")
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout)
    assert out["episodes"] == 1 and 1 <= out["env_steps"] <= 10


def test_experts_encoders_key_loads_the_named_checkpoints(tmp_path):
    """``experts.encoders`` replaces the shipped encoders by the named checkpoints, in that order."""
    import shutil

    import torch

    from emts.errors import UserError
    from emts.experts.encoder import default_checkpoint
    from emts.training import build

    base = {"algo": "emts", "scenario": "highway", "log": {"progress": False}}
    two = [str(tmp_path / "a.safetensors"), str(tmp_path / "b.safetensors")]
    shutil.copy(default_checkpoint("expert-aggressive"), two[0])
    shutil.copy(default_checkpoint("expert-normal"), two[1])
    parts = build.build_parts(from_dict(TrainConfig, {**base, "experts": {"encoders": two}}))
    shipped = build.build_parts(from_dict(TrainConfig, base))
    assert parts.experts.num_experts == 2 and shipped.experts.num_experts == 3
    obs = np.random.default_rng(0).integers(0, 256, (2, 5, 84, 84), dtype=np.uint8)
    v = torch.tensor([5.0, 12.0])
    mine, theirs = parts.experts.latents(obs, v), shipped.experts.latents(obs, v)
    torch.testing.assert_close(mine[:, 0], theirs[:, 1])  # shipped order: normal, aggressive, cruise
    torch.testing.assert_close(mine[:, 1], theirs[:, 0])
    with pytest.raises(UserError, match="experts.encoders"):
        build.build_parts(from_dict(TrainConfig, {**base, "experts": {"encoders": [str(tmp_path / "none.safetensors")]}}))


def test_consistency_loss_trains_end_to_end_and_is_logged(tmp_path):
    """`--learner.consistency_weight`: the toy run logs loss_consistency (a negative cosine, in [-1, 1])
    and the dynamics learn to predict the next representation better than at the start."""
    import csv

    from emts.training.trainer import train

    cfg = toy_config("emts", env_steps=1500, eval={"episodes": 2, "every_env_steps": 1500},
                     learner={"consistency_weight": 2.0}, log={"every_decisions": 10, "progress": False})
    train(cfg, tmp_path / "run")
    with (tmp_path / "run" / "train.csv").open() as f:
        values = [float(r["loss_consistency"]) for r in csv.DictReader(f) if r["loss_consistency"]]
    assert len(values) >= 2 and all(-1.0 <= v <= 1.0 for v in values), values
    assert values[-1] < values[0] - 0.01, values  # seen: -0.91 -> -0.98
    with pytest.raises(UserError, match="consistency_weight is not available with efficient-imitate"):
        train(toy_config("efficient-imitate", env_steps=100, learner={"consistency_weight": 1.0}), tmp_path / "ei")


def test_reanalysis_refreshes_stored_searches_and_a_resume_keeps_them(tmp_path):
    """`--targets.reanalyse_fraction`: learner batches search stored decisions again with the
    current network and overwrite their search statistics; the checkpoint keeps those (replay
    chunks hold the first searches), so a resumed run trains on the refreshed ones."""
    from emts.training.checkpoint import SEARCHES_FILE, latest_checkpoint
    from emts.training.replay import ReplayStore
    from emts.training.trainer import Trainer, train

    cfg = toy_config("emts", env_steps=1200, eval={"episodes": 2, "every_env_steps": 1200},
                     targets={"reanalyse_fraction": 0.25}, checkpoint={"every_env_steps": 200}, backend="serial")
    # serial: self-play and updates in a fixed order; frequent checkpoints: trajectories reach a replay
    # chunk before most of their refreshes, so the chunks hold stale searches the snapshot must override
    res = train(cfg, tmp_path / "run")
    updates = res.counters.learner_steps
    assert updates > 0 and 0 < res.counters.reanalysed <= updates * 16  # at most a quarter of 64 per batch
    ckpt = latest_checkpoint(tmp_path / "run")
    assert (ckpt / SEARCHES_FILE).is_file()
    state = json.loads((ckpt / "state.json").read_text())
    as_first_stored = ReplayStore(tmp_path / "run" / "replay").restore(state["replay"])
    tr = Trainer.resume(tmp_path / "run")
    try:
        assert tr.counters.reanalysed == res.counters.reanalysed
        assert tr.replay.num_decisions == as_first_stored.num_decisions
        live = np.flatnonzero(tr.replay.data["live"])
        changed = (tr.replay.data["visits"][live] != as_first_stored.data["visits"][live]).any(-1)
        assert changed.sum() > 0, res.counters.reanalysed  # 0 if the checkpoint's snapshot is not restored
        np.testing.assert_array_equal(tr.replay.data["action"][live], as_first_stored.data["action"][live])
        # each refreshed search spent the run's simulations (toy preset) on valid children only
        refreshed = live[changed]
        visits = tr.replay.data["visits"][refreshed]
        assert (visits.sum(-1) == cfg.search.num_simulations).all()
        assert (visits[~tr.replay.data["valid"][refreshed]] == 0).all()
        assert tr.reanalyse_actor.rng.bit_generator.state == state["rng"]["reanalyse_actor"]
    finally:
        tr.close()
    with pytest.raises(UserError, match="reanalyse_fraction is not available with efficient-imitate"):
        train(toy_config("efficient-imitate", env_steps=100, targets={"reanalyse_fraction": 0.5}), tmp_path / "ei")


def test_the_simulations_ramp_reaches_the_search_at_every_step(tmp_path):
    """search.simulations_start ramps linearly to num_simulations; a checkpoint's agent plans
    with the ramp's value at its env step (as the trainer's acting parameters do)."""
    from emts.api import load_agent
    from emts.config import from_dict, to_dict
    from emts.networks.muzero import MuZeroNet
    from emts.training import build
    from emts.training.config import SearchConfig, TrainConfig
    from emts.training.presets import merge, preset_for
    from emts.training.toy import make_toy_env

    ramp = SearchConfig(num_simulations=100, simulations_start=1, simulations_ramp_steps=1000)
    assert [ramp.simulations_at(t) for t in (0, 250, 1000, 10**6)] == [1, 26, 100, 100]
    assert SearchConfig(num_simulations=100).simulations_at(0) == 100  # no ramp: the full search from the start
    search = {"num_simulations": 9, "simulations_start": 1, "simulations_ramp_steps": 800}
    cfg = from_dict(TrainConfig, merge(preset_for("emts", "toy"), {"algo": "emts", "scenario": "toy", "search": search}))
    net = MuZeroNet(build.build_parts(cfg).network_config)
    obs, info = make_toy_env(cfg.toy).reset(seed=2)
    for steps, sims in ((0, 1), (400, 5), (800, 9)):
        ckpt = tmp_path / f"ckpt{steps}"
        ckpt.mkdir()
        net.save(ckpt / "model.safetensors")
        (ckpt / "state.json").write_text(json.dumps({"config": to_dict(cfg), "counters": {"env_steps": steps}}))
        agent = load_agent(ckpt)
        agent.act(obs, info)
        assert agent.explain()["visits"].sum() == sims
