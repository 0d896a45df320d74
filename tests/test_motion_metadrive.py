"""The calibrated bicycle model against MetaDrive's default vehicle (a few real trials)."""

import dataclasses

import numpy as np
import pytest

from emts.motion import calibrate as cal
from emts.motion.bicycle import DEFAULT_PARAMS


@pytest.fixture(scope="module")
def trials():
    pytest.importorskip("metadrive")
    return cal.collect(40, T=20, seed=123, scenario_seed=500, num_scenarios=2, trials_per_scenario=20)


def test_trials_are_recorded_in_the_start_frame(trials):
    s = trials["states"]
    assert s.shape == (40, 21, 4) and trials["actions"].shape == (40, 20, 2)
    np.testing.assert_allclose(s[:, 0, :3], 0.0, atol=1e-6)
    assert cal.usable(trials).mean() > 0.7
    assert len(np.unique(trials["brake"])) == 2  # two scenario seeds, two brake-force draws


def test_package_default_predicts_metadrive(trials):
    e = cal.errors(trials, DEFAULT_PARAMS)
    assert e["one_step"]["pos_m"] < 0.05
    assert e["10_step"]["fde_m"] < 0.5
    # a wrong model is visibly worse: the check can fail
    wrong = dataclasses.replace(DEFAULT_PARAMS, max_steer=0.4 * DEFAULT_PARAMS.max_steer,
                                accel_gain=0.4 * DEFAULT_PARAMS.accel_gain, brake_gain=0.5 * DEFAULT_PARAMS.brake_gain)
    assert cal.errors(trials, wrong)["10_step"]["fde_m"] > 2 * e["10_step"]["fde_m"]


def test_fit_recovers_from_a_perturbed_start(trials):
    start = dataclasses.replace(DEFAULT_PARAMS, accel_gain=1.8, max_steer=0.5)
    fitted = cal.fit(trials, init=start, iters=2)
    assert abs(fitted.accel_gain - DEFAULT_PARAMS.accel_gain) < abs(start.accel_gain - DEFAULT_PARAMS.accel_gain) / 2
    assert abs(fitted.max_steer - DEFAULT_PARAMS.max_steer) < 0.05
    assert cal.errors(trials, fitted)["10_step"]["fde_m"] < 0.75 * cal.errors(trials, start)["10_step"]["fde_m"]
