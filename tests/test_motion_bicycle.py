"""Kinematic bicycle model: closed forms, numpy vs torch, lag, limits, parameters."""

import dataclasses
import math

import numpy as np
import pytest
import torch

from emts.errors import UserError
from emts.motion.bicycle import DEFAULT_PARAMS, BicycleParams, initial_state, rollout_np, rollout_torch
from emts.motion.library import throttle_for_accel

# An ideal vehicle: no steering lag, no friction limit, no drag, no coasting loss.
IDEAL = dataclasses.replace(DEFAULT_PARAMS, steer_response=(1.0,), max_lat_accel=1e9, turn_drag=0.0, coast_decel=0.0)


def test_straight_line_constant_acceleration_matches_closed_form():
    v0, thr, T = 4.0, 0.5, 30
    a = IDEAL.accel_gain * thr
    states = rollout_np(initial_state(v0), np.tile([thr, 0.0], (T, 1)), IDEAL)
    t = np.arange(1, T + 1) * IDEAL.dt
    np.testing.assert_allclose(states[:, 0], v0 * t + 0.5 * a * t ** 2, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(states[:, 3], v0 + a * t, rtol=1e-12)
    np.testing.assert_array_equal(states[:, 1:3], 0.0)


def test_constant_steer_follows_a_circle():
    v0, steer, T = 6.0, 0.4, 40
    states = rollout_np(initial_state(v0), np.tile([0.0, steer], (T, 1)), IDEAL)
    tan_d = math.tan(steer * IDEAL.max_steer)
    kappa = tan_d / math.hypot(IDEAL.wheelbase, IDEAL.cg_to_rear * tan_d)
    beta = math.asin(IDEAL.cg_to_rear * kappa)  # slip angle of the reference point
    R = 1.0 / kappa
    s = v0 * np.arange(1, T + 1) * IDEAL.dt
    x = R * (np.sin(beta + kappa * s) - math.sin(beta))
    y = R * (math.cos(beta) - np.cos(beta + kappa * s))
    np.testing.assert_allclose(states[:, 0], x, atol=1e-9)
    np.testing.assert_allclose(states[:, 1], y, atol=1e-9)
    np.testing.assert_allclose(states[:, 2], kappa * s, atol=1e-12)
    np.testing.assert_allclose(states[:, 3], v0)
    # radius check independent of the formula above: all points equidistant from the centre
    centre = np.array([-R * math.sin(beta), R * math.cos(beta)])
    np.testing.assert_allclose(np.linalg.norm(states[:, :2] - centre, axis=1), R, rtol=1e-9)


def test_braking_to_a_stop_matches_closed_form():
    v0, thr, T = 5.0, -0.1, 30  # below the brake knee: decel = brake_gain * 0.1
    decel = IDEAL.brake_gain * -thr
    assert decel < IDEAL.brake_limit + IDEAL.brake_limit_slope * -thr
    states = rollout_np(initial_state(v0), np.tile([thr, 0.0], (T, 1)), IDEAL)
    t = np.arange(1, T + 1) * IDEAL.dt
    t_stop = v0 / decel
    assert t_stop < t[-1]
    tt = np.minimum(t, t_stop)
    np.testing.assert_allclose(states[:, 0], v0 * tt - 0.5 * decel * tt ** 2, atol=1e-12)
    np.testing.assert_allclose(states[:, 3], np.maximum(v0 - decel * t, 0.0), atol=1e-12)
    assert states[-1, 3] == 0.0 and states[-1, 0] == pytest.approx(v0 ** 2 / (2 * decel))


def test_engine_cuts_off_above_v_max_and_coasting_decelerates():
    p = DEFAULT_PARAMS
    s = rollout_np(initial_state(p.v_max + 1.0), np.tile([1.0, 0.0], (3, 1)), p)
    assert s[0, 3] == pytest.approx(p.v_max + 1.0 - p.coast_decel * p.dt)
    s = rollout_np(initial_state(10.0), np.zeros((1, 2)), p)
    assert s[0, 3] == pytest.approx(10.0 - p.coast_decel * p.dt)


def test_numpy_and_torch_agree():
    rng = np.random.default_rng(1)
    s0 = np.concatenate([rng.normal(size=(64, 3)), rng.uniform(0, 25, (64, 1))], -1)
    acts = rng.uniform(-1.2, 1.2, (64, 10, 2))
    prev = rng.uniform(-1, 1, (64, 3))
    for p in (DEFAULT_PARAMS, IDEAL):
        ref = rollout_np(s0, acts, p, prev_steer=prev)
        out = rollout_torch(torch.tensor(s0), torch.tensor(acts), p, prev_steer=torch.tensor(prev)).numpy()
        np.testing.assert_allclose(out, ref, atol=1e-9)
        out32 = rollout_torch(torch.tensor(s0, dtype=torch.float32), torch.tensor(acts, dtype=torch.float32), p).numpy()
        np.testing.assert_allclose(out32, rollout_np(s0, acts, p), atol=2e-3)


def test_torch_model_is_differentiable():
    acts = torch.zeros(4, 10, 2, dtype=torch.float64)
    acts[..., 0] = 0.3
    acts[..., 1] = 0.1
    acts.requires_grad_(True)
    states = rollout_torch(initial_state(torch.full((4,), 8.0, dtype=torch.float64)), acts)
    states[:, -1, 1].sum().backward()  # final lateral position
    g = acts.grad
    assert torch.isfinite(g).all()
    assert (g[:, :-1, 1] > 0).all()  # more left steer earlier -> further left at the end


def test_inputs_are_clipped_and_shapes_broadcast():
    a = np.array([[[2.0, -3.0]] * 5])
    np.testing.assert_allclose(rollout_np(initial_state(np.array([7.0])), a), rollout_np(initial_state(np.array([7.0])), np.clip(a, -1, 1)))
    out = rollout_np(initial_state(5.0), np.zeros((3, 2, 7, 2)))
    assert out.shape == (3, 2, 7, 4)
    with pytest.raises(ValueError):
        rollout_np(np.zeros(3), np.zeros((5, 2)))


def test_steering_lag_and_prev_steer():
    p = DEFAULT_PARAMS
    acts = np.tile([0.0, 0.2], (6, 1))
    from_straight = rollout_np(initial_state(10.0), acts, p)
    held = rollout_np(initial_state(10.0), acts, p, prev_steer=np.array(0.2))
    yaw_straight = np.diff(np.concatenate([[0.0], from_straight[:, 2]]))
    yaw_held = np.diff(np.concatenate([[0.0], held[:, 2]]))
    # from straight the heading change builds up over len(steer_response) steps; held: immediate
    assert yaw_straight[0] < 0.5 * yaw_held[0]
    np.testing.assert_allclose(yaw_straight[len(p.steer_response) - 1:], yaw_held[len(p.steer_response) - 1:], rtol=2e-2)
    np.testing.assert_allclose(yaw_held, yaw_held[0], rtol=2e-2)


def test_lateral_acceleration_is_limited():
    p = DEFAULT_PARAMS
    s = rollout_np(initial_state(20.0), np.tile([0.05, 1.0], (10, 1)), p)
    yaw_rate = np.diff(s[:, 2]) / p.dt
    assert (s[1:, 3] * yaw_rate).max() <= p.max_lat_accel * 1.01


def test_throttle_inverse_reproduces_accelerations():
    p = DEFAULT_PARAMS
    v = np.full(7, 12.0)
    acc = np.array([-9.0, -4.0, -1.0, -0.1, 0.0, 1.0, 2.5])
    thr = throttle_for_accel(acc, v, p)
    s = rollout_np(initial_state(v), np.stack([thr, np.zeros_like(thr)], -1)[:, None], p)
    np.testing.assert_allclose((s[:, 0, 3] - v) / p.dt, acc, atol=2e-3)


def test_params_validation_and_round_trip():
    p = BicycleParams.from_dict(DEFAULT_PARAMS.to_dict())
    assert p == DEFAULT_PARAMS
    with pytest.raises(UserError, match="unknown bicycle parameter"):
        BicycleParams.from_dict({"wheel_base": 2.5})
    with pytest.raises(UserError, match="sum to 1"):
        BicycleParams.from_dict({"steer_response": [0.5, 0.2]})
    with pytest.raises(UserError, match="max_steer"):
        BicycleParams.from_dict({"max_steer": 2.0})
