import numpy as np
import pytest

from emts.envs.config import RewardConfig
from emts.envs.reward import Outcome, reward_terms, termination_term, total_reward

NONE = Outcome(False, False, False, False)


def test_driving_term_is_progress_in_metres():
    cfg = RewardConfig()
    t = reward_terms(cfg, 1.7, 0.0, np.zeros(2), np.zeros(2), NONE)
    assert t.driving == pytest.approx(1.7)
    assert total_reward(cfg, t) == pytest.approx(cfg.c1 * 1.7)


@pytest.mark.parametrize("speed, expected", [(0.0, 0.0), (40.0, 0.5), (80.0, 1.0), (120.0, 1.0)])
def test_speed_term(speed, expected):
    cfg = RewardConfig(max_speed_kmh=80.0)
    t = reward_terms(cfg, 0.0, speed, np.zeros(2), np.zeros(2), NONE)
    assert t.speed == pytest.approx(expected)
    assert total_reward(cfg, t) == pytest.approx(cfg.c2 * expected)


def test_jerk_term_penalises_change_of_action():
    cfg = RewardConfig()
    same = reward_terms(cfg, 0.0, 0.0, np.array([0.3, -0.2]), np.array([0.3, -0.2]), NONE)
    assert same.jerk == 0.0
    full = reward_terms(cfg, 0.0, 0.0, np.array([1.0, 1.0]), np.array([-1.0, -1.0]), NONE)
    assert full.jerk == pytest.approx(-1.0)  # largest possible change
    half = reward_terms(cfg, 0.0, 0.0, np.array([1.0, 0.0]), np.array([0.0, 0.0]), NONE)
    assert half.jerk == pytest.approx(-1.0 / 8.0)
    assert total_reward(cfg, half) == pytest.approx(cfg.c3 * -1.0 / 8.0)


@pytest.mark.parametrize("outcome, attr", [
    (Outcome(True, False, False, False), "success"),
    (Outcome(False, True, False, False), "crash"),
    (Outcome(False, False, True, False), "out_of_road"),
    (Outcome(False, False, False, True), "timeout"),
    (Outcome(True, True, False, False), "success"),  # success wins on the last step
])
def test_termination_term(outcome, attr):
    cfg = RewardConfig(success=2.0, crash=-3.0, out_of_road=-4.0, timeout=-5.0, c4=10.0)
    assert termination_term(cfg, outcome) == getattr(cfg, attr)
    t = reward_terms(cfg, 0.0, 0.0, np.zeros(2), np.zeros(2), outcome)
    assert total_reward(cfg, t) == pytest.approx(10.0 * getattr(cfg, attr))
    assert termination_term(cfg, NONE) == 0.0


def test_total_is_weighted_sum():
    cfg = RewardConfig(c1=2.0, c2=3.0, c3=4.0, c4=5.0, crash=-1.0, max_speed_kmh=100.0)
    t = reward_terms(cfg, 0.5, 50.0, np.array([0.0, 1.0]), np.zeros(2), Outcome(False, True, False, False))
    assert total_reward(cfg, t) == pytest.approx(2 * 0.5 + 3 * 0.5 + 4 * (-1 / 8) + 5 * -1.0)
