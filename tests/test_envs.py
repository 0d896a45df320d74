"""Real MetaDrive episodes (short ones) in all three scenarios."""

import gymnasium as gym
import numpy as np
import pytest

import emts  # noqa: F401  (registers the gym ids)
from emts.envs import OBS_SHAPE, SCENARIOS, make_env
from emts.envs.skill import SkillEnv, execute_skill
from emts.errors import SimulatorError, UserError


def _rollout(env, seed, actions):
    obs, info = env.reset(seed=seed)
    frames, rewards = [obs], []
    for a in actions:
        obs, r, term, trunc, info = env.step(a)
        frames.append(obs)
        rewards.append(r)
        if term or trunc:
            break
    return np.stack(frames), np.array(rewards), info


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_real_episode_spaces_timeout_and_determinism(scenario):
    env = gym.make(f"emts/{scenario}-v0", time_limit=25)
    try:
        obs, info = env.reset(seed=100003)
        assert obs.shape == OBS_SHAPE and obs.dtype == np.uint8
        assert env.observation_space.contains(obs)
        assert info["time_limit"] == 25
        actions = [np.array([0.3, 0.0])] * 40
        f1, r1, last = _rollout(env, 100003, actions)
        # 25 steps of gentle driving: the time limit ends it, as a truncation
        assert len(r1) == 25 and last["timeout"] and not last["success"]
        assert 0.0 < last["route_completion"] < 1.0
        assert last["reward_terms"]["termination"] == env.unwrapped.cfg.reward.timeout
        assert f1[-1].max() > 0  # the bird's-eye view shows the road
        f2, r2, _ = _rollout(env, 100003, actions)
        # Same seed, same episode: Bullet's physics after several resets differs at ~1e-9 m/s,
        # so rewards are compared to 1e-6 and frames may differ in a rare boundary pixel.
        assert f1.shape == f2.shape and (f1 != f2).mean() < 1e-4
        np.testing.assert_allclose(r1, r2, rtol=0, atol=1e-6)
        f3, _, _ = _rollout(env, 100004, actions)
        assert not np.array_equal(f1, f3)  # another seed is another scenario
    finally:
        env.close()


def test_out_of_road_terminates_with_its_penalty():
    with make_env("highway") as env:
        _, rewards, info = _rollout(env, 100000, [np.array([1.0, 1.0])] * 200)
        assert info["out_of_road"] and not info["timeout"] and not info["success"]
        assert len(rewards) < 200
        assert info["reward_terms"]["termination"] == env.cfg.reward.out_of_road


def test_crash_terminates_with_its_penalty():
    # Full throttle straight into the traffic ahead (seed chosen from a measured rollout).
    with make_env("highway") as env:
        for seed in range(100000, 100010):
            _, _, info = _rollout(env, seed, [np.array([1.0, 0.0])] * 300)
            if info["crash"]:
                break
        assert info["crash"], "no crash in 10 seeds of full throttle into traffic"
        assert info["reward_terms"]["termination"] == env.cfg.reward.crash


def test_success_with_idm_on_a_short_route():
    from emts.evaluation.evaluate import run_episode
    from emts.experts.drivers import make_driver

    with make_env("roundabout", time_limit=1500) as env:
        results = [run_episode(env, make_driver("idm"), s) for s in (100001, 100002)]
    assert any(r.success for r in results), results
    ok = next(r for r in results if r.success)
    assert ok.route_completion > 0.9 and not ok.crash and not ok.timeout


def test_intersection_tasks_follow_the_seed():
    with make_env("intersection") as env:
        tasks = {}
        for seed in range(100000, 100004):
            _, info = env.reset(seed=seed)
            tasks[info["task"]] = env.vehicle.navigation.total_length
    assert set(tasks) == {"straight", "left", "right", "uturn"}
    assert len(set(round(v) for v in tasks.values())) == 4  # four different routes


def test_skill_execution_sums_rewards_and_stops_early():
    with make_env("highway", time_limit=15) as env:
        _, reset_info = env.reset(seed=100002)
        assert reset_info["time_left"] == 1.0 and env.progress_info()["time_left"] == 1.0
        step = execute_skill(env, np.tile([0.5, 0.0], (10, 1)))
        assert step.steps == 10 and not step.terminated
        # the clock a time-aware value reads: a third of the 15-step limit is left
        assert step.info["time_left"] == pytest.approx(5 / 15) and env.progress_info() == pytest.approx(
            {"time_left": 5 / 15, "route_completion": step.info["route_completion"]})
        assert step.info["route_completion"] > reset_info["route_completion"]
        assert step.reward == pytest.approx(sum(step.info["skill_rewards"]))
        step = execute_skill(env, np.tile([0.5, 0.0], (10, 1)))
        assert step.steps == 5 and step.truncated and step.info["timeout"]  # limit hit at 15
        assert step.info["time_left"] == 0.0
        skill_env = SkillEnv(env, horizon=10)
        skill_env.reset(seed=100002)
        _, r, _, _, info = skill_env.step(np.tile([0.5, 0.0], (10, 1)))
        assert info["skill_steps"] == 10 and r == pytest.approx(sum(info["skill_rewards"]))
        with pytest.raises(ValueError):
            execute_skill(env, np.zeros(2))


def test_unknown_scenario_and_seed_out_of_range():
    with pytest.raises(UserError, match="unknown scenario"):
        make_env("mountain")
    with make_env("highway") as env:
        with pytest.raises(UserError, match="outside"):
            env.reset(seed=10**9)


def test_3d_rendering_without_assets_is_a_clear_error():
    from emts.envs.offline import metadrive_assets_present, prepare_metadrive

    if metadrive_assets_present():
        pytest.skip("the full MetaDrive asset pack is installed here")
    with pytest.raises(SimulatorError, match="asset pack"):
        prepare_metadrive(render_3d=True)


def test_an_env_starts_no_sound_thread_and_the_mixer_stays_available():
    """MetaDrive's view calls pygame.init(); in an emts env that must not open an audio device
    (SDL's audio thread), while a user's own pygame.mixer.init() still works. In a fresh
    interpreter, since this one may have pygame initialised already."""
    import subprocess
    import sys

    code = (
        "import os, gymnasium as gym, emts, pygame\n"
        "env = gym.make('emts/highway-v0', time_limit=10); env.reset(seed=100000); env.step([0.2, 0.0])\n"
        "names = lambda: sorted(open(f'/proc/self/task/{t}/comm').read().strip() for t in os.listdir('/proc/self/task'))\n"
        "print(pygame.get_init(), pygame.mixer.get_init(), [n for n in names() if n.startswith('SDLAudio')])\n"
        "pygame.mixer.init(); print(pygame.mixer.get_init() is not None); env.close()\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    first, second = r.stdout.strip().splitlines()[-2:]
    assert first == "True None []"
    assert second == "True"
