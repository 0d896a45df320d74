"""Targets with known answers: n-step values (episode ends), posterior policy target, unroll masks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from emts.training.replay import ReplayBuffer, ReplaySpec, Trajectory
from emts.training.targets import make_unroll_batch, nstep_value_targets, policy_targets

K = 3


def _spec(experts: bool = True) -> ReplaySpec:
    return ReplaySpec(obs_shape=(1, 2, 2), action_width=1, num_children=K, num_experts=2 if experts else 0,
                      latent_dim=1 if experts else 0)


def _traj(rewards, values, terminal=True, bootstrap=0.0, visits=None, log_p_me=None, spec=None) -> Trajectory:
    spec = spec or _spec()
    n = len(rewards)
    data = {name: np.zeros((n, *shape), dtype) for name, (shape, dtype) in spec.fields.items()}
    data["reward"][:] = rewards
    data["root_value"][:] = values
    data["action"][:, 0] = np.arange(n)
    data["obs"][:] = np.arange(n, dtype=np.uint8)[:, None, None, None]
    data["valid"][:] = True
    data["visits"][:] = visits if visits is not None else [1, 0, 0]
    data["steps"][:] = 10
    if "log_p_me" in data:
        data["log_p_me"][:] = log_p_me if log_p_me is not None else 0.0
    return Trajectory(data, terminal, bootstrap)


def test_nstep_values_hand_computed_with_episode_ends():
    r, v = [1.0, 2.0, 3.0, 4.0], [10.0, 20.0, 30.0, 40.0]
    # discount 0.5, n = 2: z_p = r_p + 0.5 r_{p+1} + 0.25 v_{p+2}; at the end the tail is 0 (terminal)
    terminal = nstep_value_targets(r, v, True, 0.0, 0.5, 2)
    np.testing.assert_allclose(terminal, [1 + 1 + 7.5, 2 + 1.5 + 10.0, 3 + 2.0, 4.0])
    # a cut (non-terminal) episode bootstraps from the value after its last decision (8)
    cut = nstep_value_targets(r, v, False, 8.0, 0.5, 2)
    np.testing.assert_allclose(cut, [9.5, 13.5, 3 + 2.0 + 0.25 * 8, 4.0 + 0.5 * 8])
    # n = 1 is the one-step TD target
    np.testing.assert_allclose(nstep_value_targets(r, v, True, 0.0, 0.5, 1), [1 + 10, 2 + 15, 3 + 20, 4.0])


@pytest.mark.parametrize("terminal, boot", [(True, 0.0), (False, 8.0)])
def test_batched_targets_equal_reference_and_mask_past_the_end(terminal, boot):
    buf = ReplayBuffer(_spec(), 64)
    buf.add(_traj([5.0, 5.0], [1.0, 1.0]))  # another trajectory in front, so indices are offset
    buf.add(_traj([1.0, 2.0, 3.0, 4.0], [10.0, 20.0, 30.0, 40.0], terminal, boot))
    ref = nstep_value_targets([1.0, 2.0, 3.0, 4.0], [10.0, 20.0, 30.0, 40.0], terminal, boot, 0.5, 2)
    b = make_unroll_batch(buf, np.array([2, 4, 5]), unroll=2, discount=0.5, td_steps=2)
    # start p=0 (flat 2): all inside
    np.testing.assert_allclose(b.values[0], ref[0:3], rtol=1e-6)
    np.testing.assert_array_equal(b.value_mask[0], [1, 1, 1])
    np.testing.assert_allclose(b.rewards[0], [1.0, 2.0])
    np.testing.assert_array_equal(b.actions[0, :, 0], [0, 1])
    # start p=2 (flat 4): step 2 is past the end
    np.testing.assert_allclose(b.values[1, :2], ref[2:4], rtol=1e-6)
    assert b.values[1, 2] == 0.0 and b.value_mask[1, 2] == float(terminal)
    np.testing.assert_array_equal(b.policy_mask[1], [1, 1, 0])
    # start p=3 (flat 5): steps 1, 2 past the end; reward of step 1 is 0 (absorbing) if terminal, else untrained
    np.testing.assert_allclose(b.rewards[2], [4.0, 0.0])
    np.testing.assert_array_equal(b.reward_mask[2], [1.0, float(terminal)])
    np.testing.assert_array_equal(b.value_mask[2], [1.0, float(terminal), float(terminal)])
    np.testing.assert_array_equal(b.actions[2, :, 0], [3, 3])  # the last real action repeated
    assert b.obs.image[0, 0, 0, 0] == 0 and b.obs.image[2, 0, 0, 0] == 3


def test_unroll_batch_carries_the_speed_at_its_start_only_when_stored():
    spec = ReplaySpec(obs_shape=(1, 2, 2), action_width=1, num_children=K, inputs=("speed",))
    buf = ReplayBuffer(spec, 16)
    t = _traj([1.0, 2.0, 3.0], [0.0, 0.0, 0.0], spec=spec)
    t.data["speed"][:] = [4.0, 5.5, 7.0]
    buf.add(t)
    b = make_unroll_batch(buf, np.array([0, 2, 1]), unroll=2, discount=0.9, td_steps=2)
    np.testing.assert_array_equal(b.obs.speed, [4.0, 7.0, 5.5])
    assert b.obs.progress is None
    plain = ReplayBuffer(_spec(experts=False), 16)
    plain.add(_traj([1.0], [0.0], spec=_spec(experts=False)))
    assert make_unroll_batch(plain, np.array([0]), unroll=2, discount=0.9, td_steps=2).obs.speed is None


def test_posterior_target_hand_computed_through_the_unroll_path():
    visits = [3, 1, 0]
    p_me = [0.2, 0.5, 0.3]
    lam = 0.5
    # pi ∝ p_ME^(1/lambda) * exp(N): [0.04 e^3, 0.25 e, 0.09]
    raw = [0.04 * math.e ** 3, 0.25 * math.e, 0.09]
    expected_exp = np.array(raw) / sum(raw)
    # with MuZero's w = N / sum N: [0.04 * 0.75, 0.25 * 0.25, 0]
    lin = np.array([0.03, 0.0625, 0.0])
    expected_lin = lin / lin.sum()
    buf = ReplayBuffer(_spec(), 16)
    buf.add(_traj([1.0, 1.0], [0.0, 0.0], visits=visits, log_p_me=np.log(p_me)))
    for weight, expected in (("exp", expected_exp), ("linear", expected_lin)):
        b = make_unroll_batch(buf, np.array([0]), 1, 0.9, 2, policy_kind="posterior", lam=lam, visit_weight=weight)
        np.testing.assert_allclose(b.policy[0, 0], expected, rtol=1e-5)
        np.testing.assert_allclose(b.policy[0].sum(-1), [1.0, 1.0], rtol=1e-6)
    # exp(N / sum N): [0.04 e^0.75, 0.25 e^0.25, 0.09 e^0]
    raw = np.array([0.04 * math.exp(0.75), 0.25 * math.exp(0.25), 0.09])
    b = make_unroll_batch(buf, np.array([0]), 1, 0.9, 2, policy_kind="posterior", lam=lam, visit_weight="exp_normalized")
    np.testing.assert_allclose(b.policy[0, 0], raw / raw.sum(), rtol=1e-5)
    # MuZero's visit target ignores the experts
    b = make_unroll_batch(buf, np.array([0]), 1, 0.9, 2, policy_kind="visits")
    np.testing.assert_allclose(b.policy[0, 0], [0.75, 0.25, 0.0])


def test_a_gumbel_roots_improved_policy_replaces_the_visit_shares():
    """With search.root_selection gumbel the replay stores softmax(log P + sigma(Q)) and the
    policy target uses it where the visit shares would be: alone (MuZero's target) or times
    p_ME^(1/lambda) (the posterior); the stored visits no longer matter."""
    spec = ReplaySpec(obs_shape=(1, 2, 2), action_width=1, num_children=K, num_experts=2, latent_dim=1,
                      improved_policy=True)
    assert ReplaySpec.from_json(spec.to_json()) == spec
    assert ReplaySpec.from_json({k: v for k, v in spec.to_json().items() if k != "improved_policy"}) == _spec()
    t = _traj([1.0, 1.0], [0.0, 0.0], visits=[3, 1, 0], log_p_me=np.log([0.2, 0.5, 0.3]), spec=spec)
    t.data["improved_policy"][:] = [0.1, 0.6, 0.3]
    buf = ReplayBuffer(spec, 16)
    buf.add(t)
    b = make_unroll_batch(buf, np.array([0]), 1, 0.9, 2, policy_kind="visits")
    np.testing.assert_allclose(b.policy[0, 0], [0.1, 0.6, 0.3], rtol=1e-6)
    raw = np.array([0.04 * 0.1, 0.25 * 0.6, 0.09 * 0.3])  # lambda 0.5: p_ME^2 * improved
    b = make_unroll_batch(buf, np.array([0]), 1, 0.9, 2, policy_kind="posterior", lam=0.5, visit_weight="exp")
    np.testing.assert_allclose(b.policy[0, 0], raw / raw.sum(), rtol=1e-5)


def test_policy_targets_respect_invalid_children_and_no_experts():
    visits = np.array([[2, 2, 0]])
    valid = np.array([[True, False, True]])
    out = policy_targets(visits, valid, None, "posterior", 1.0, "exp")  # no experts -> visits
    np.testing.assert_allclose(out, [[1.0, 0.0, 0.0]])
    out = policy_targets(visits, valid, np.zeros((1, 3)), "posterior", 1.0, "exp")
    np.testing.assert_allclose(out, [[math.e ** 2 / (math.e ** 2 + 1), 0.0, 1 / (math.e ** 2 + 1)]], rtol=1e-6)


def test_shipped_training_configs_load():
    """configs/ files load as `emts train --config` reads them; the demo reads configs/demo.yaml,
    which names the embedded base `demo` (the one copy of the demo's settings)."""
    from pathlib import Path
    from types import SimpleNamespace

    from emts.config import read_yaml, to_dict
    from emts.training.cli import load_train_config
    from emts.training.demo import demo_config

    root = Path(__file__).parents[1] / "configs"
    for name in ("demo", "toy", "emts_highway", "muzero", "smz-discrete", "smz-continuous"):
        cfg = load_train_config(SimpleNamespace(config_file=str(root / f"{name}.yaml")))
        assert cfg.algo in ("emts", "muzero", "smz-discrete", "smz-continuous")
    assert read_yaml(root / "demo.yaml")["base"] == "demo"
    assert to_dict(demo_config()) == to_dict(demo_config(root / "does-not-exist.yaml"))  # the wheel's fallback
    assert demo_config().scenario == "highway"


def test_preset_merge_never_aliases_the_presets():
    from emts.training.presets import merge, preset_for
    from emts.training.scenarios import TRAINING_SCENARIOS

    d = preset_for("emts", "toy")
    d["search"]["num_simulations"] = 999
    assert TRAINING_SCENARIOS["toy"].preset["search"]["num_simulations"] == 16
    m = merge({"a": {"b": 1}}, {"a": {"c": 2}, "d": [1]})
    assert m == {"a": {"b": 1, "c": 2}, "d": [1]}




def test_unroll_batch_next_observations_for_the_consistency_loss():
    """t+1..t+J, the last real observation repeated past the end and masked there."""
    buf = ReplayBuffer(_spec(), 64)
    buf.add(_traj([5.0, 5.0], [1.0, 1.0]))
    buf.add(_traj([1.0, 2.0, 3.0, 4.0], [10.0, 20.0, 30.0, 40.0]))
    b = make_unroll_batch(buf, np.array([2, 4, 5]), unroll=2, discount=0.5, td_steps=2, next_obs=True)
    assert b.next_obs.image.shape == (3, 2, 1, 2, 2)
    np.testing.assert_array_equal(b.next_obs.image[:, :, 0, 0, 0], [[1, 2], [3, 3], [3, 3]])
    np.testing.assert_array_equal(b.next_obs_mask, [[1, 1], [1, 0], [0, 0]])
    plain = make_unroll_batch(buf, np.array([2]), unroll=2, discount=0.5, td_steps=2)
    assert plain.next_obs is None and plain.next_obs_mask is None
