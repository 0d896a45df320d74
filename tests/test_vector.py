from functools import partial

import numpy as np
import pytest

from emts.envs.toy import CountingEnv, crash_worker, hang_worker, worker_pid
from emts.envs.vector import ProcessVectorEnv


@pytest.fixture
def venv():
    v = ProcessVectorEnv(partial(CountingEnv, 50), 2, timeout_s=3.0)
    yield v
    v.close()


def test_batched_step_and_skill(venv):
    obs, infos = venv.reset([1, 2])
    assert obs.shape == (2, 5, 84, 84) and [i["seed"] for i in infos] == [1, 2]
    assert infos[0]["pid"] != infos[1]["pid"]
    obs, rew, term, trunc, infos = venv.step(np.zeros((2, 2)))
    assert (obs[:, 0, 0, 0] == 1).all() and (rew == 1).all()
    obs, rew, term, trunc, infos = venv.step(np.zeros((2, 10, 2)))  # one skill of 10 steps each
    assert (obs[:, 0, 0, 0] == 11).all() and (rew == 10).all()
    assert [i["skill_steps"] for i in infos] == [10, 10]


def test_crashed_worker_is_restarted_and_reported(venv):
    venv.reset([0, 0])
    pids = [r for _, r in venv.call(worker_pid, [(), ()])]
    results = venv.call(crash_worker, [(), ()], indices=[1])
    assert results[0][0] is False and results[0][1].startswith("died")
    assert len(venv.failures) == 1 and venv.failures[0].index == 1
    new_pids = [r for _, r in venv.call(worker_pid, [(), ()])]
    assert new_pids[0] == pids[0] and new_pids[1] != pids[1]
    obs, _ = venv.reset([5, 6])  # the restarted worker serves again
    assert obs.shape[0] == 2


def test_hung_worker_times_out_without_hanging_the_caller(venv):
    import time

    venv.reset([0, 0])
    t0 = time.monotonic()
    results = venv.call(hang_worker, [(30.0,)], indices=[0])
    assert time.monotonic() - t0 < 15
    assert results[0] == (False, "timeout")
    assert venv.failures[-1].reason == "timeout"
    _, rew, *_ = venv.step(np.zeros((2, 2)))
    assert (rew == 1).all()


def test_map_unordered_retries_a_task_whose_worker_died(venv):
    out = sorted(venv.map_unordered(worker_pid, [()] * 5))
    assert [k for k, _, _ in out] == list(range(5)) and all(ok for _, ok, _ in out)
    out = list(venv.map_unordered(crash_worker, [()], retries=1))
    assert out == [(0, False, out[0][2])] and out[0][2].startswith("died")
    assert len(venv.failures) == 2  # first try and the retry


def test_step_of_dead_worker_flags_the_slot(venv):
    venv.reset([0, 0])
    venv._procs[0].kill()
    venv._procs[0].join()
    _, _, _, trunc, infos = venv.step(np.zeros((2, 2)))
    assert trunc[0] and "worker_failure" in infos[0] and "worker_failure" not in infos[1]


def test_real_metadrive_workers():
    from emts.envs import make_env

    with ProcessVectorEnv(partial(make_env, "highway", time_limit=30), 2, timeout_s=60) as v:
        obs, infos = v.reset([100000, 100000])
        np.testing.assert_array_equal(obs[0], obs[1])  # same seed in two processes, same scenario
        obs, rew, term, trunc, infos = v.step(np.tile([0.5, 0.0], (2, 10, 1)))
        assert rew[0] == pytest.approx(rew[1]) and rew[0] > 0
        assert [i["skill_steps"] for i in infos] == [10, 10]


def slow_task(env, seconds: float) -> float:
    import time

    time.sleep(seconds)
    return seconds


def test_map_unordered_tasks_may_outlast_the_request_timeout(venv):
    """A whole episode is one task: it may take longer than one step's timeout (3 s here)."""
    out = list(venv.map_unordered(slow_task, [(3.5,)]))
    assert out == [(0, True, 3.5)]
    out = list(venv.map_unordered(slow_task, [(3.0,)], retries=0, task_timeout_s=0.5))
    assert out[0][:2] == (0, False) and "timeout" in out[0][2]
