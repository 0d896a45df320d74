"""Same seed, same episode: Gymnasium's checker on all six ids, and evaluation independent of workers."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import numpy as np
import pytest

from emts.envs import register_envs

IDS = [f"emts/{s}{p}-v0" for p in ("", "-paper") for s in ("highway", "roundabout", "intersection")]


def test_six_ids_are_registered():
    import gymnasium as gym

    register_envs()
    assert all(i in gym.registry for i in IDS)
    assert gym.registry["emts/roundabout-paper-v0"].kwargs == {"scenario": "roundabout", "protocol": "paper"}


@pytest.mark.slow  # six MetaDrive engines one after another: about 40 s idle, 2 min on a loaded machine
def test_check_env_passes_on_all_six_ids_in_one_process():
    """MetaDrive is one engine per process: each env is closed before the next. Run in a fresh
    interpreter so the engines the other tests started do not matter. check_env resets with
    seed 123 twice and compares the steps bit for bit (it failed on the roundabout and the
    intersection while MetaDrive recycled vehicle objects across resets)."""
    code = textwrap.dedent(f"""
        import warnings
        import gymnasium as gym
        from gymnasium.utils.env_checker import check_env
        import emts.envs
        for env_id in {IDS!r}:
            env = gym.make(env_id).unwrapped
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                check_env(env, skip_render_check=True)
            env.close()
            print("ok", env_id, flush=True)
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.count("ok ") == 6


def _roll(env, seed: int, steps: int) -> tuple[np.ndarray, np.ndarray]:
    env.reset(seed=seed)
    rewards, positions = [], []
    for k in range(steps):
        _, r, term, trunc, _ = env.step(np.array([0.6, 0.05 * np.sin(k / 5)]))
        rewards.append(r)
        positions.append(np.asarray(env.vehicle.position))
        if term or trunc:
            break
    return np.array(rewards), np.array(positions)


def test_same_seed_same_episode_after_other_episodes():
    """An episode must not depend on what the process simulated before it (bitwise)."""
    from emts.envs.scenarios import make_env

    import warnings

    from gymnasium.utils.env_checker import check_env

    env = make_env("roundabout")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            check_env(env, skip_render_check=True)  # failed intermittently here before the fix
        first = _roll(env, 123, 40)
        _roll(env, 7, 40)
        again = _roll(env, 123, 40)
    finally:
        env.close()
    assert np.array_equal(first[0], again[0]) and np.array_equal(first[1], again[1])


def test_evaluation_does_not_depend_on_the_worker_count():
    from emts.envs.config import EnvConfig
    from emts.evaluation.evaluate import EvalRequest, evaluate

    cfg = EnvConfig(scenario="roundabout", time_limit=60)
    # one process drives seeds a, b, c in turn; with two workers, c runs on a fresh process
    one, r1 = evaluate(EvalRequest(cfg, "idm", episodes=3, workers=1), progress=False)
    two, r2 = evaluate(EvalRequest(cfg, "idm", episodes=3, workers=2), progress=False)
    assert [r.seed for r in r1] == [r.seed for r in r2]
    assert [r.episode_return for r in r1] == [r.episode_return for r in r2]
    assert [r.route_completion for r in r1] == [r.route_completion for r in r2]
