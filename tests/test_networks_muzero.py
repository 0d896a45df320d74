import dataclasses
import json

import pytest
import torch
import torch.nn.functional as F

from emts.config import from_dict, to_dict
from emts.errors import UserError
from emts.networks.distributions import Categorical, TanhGaussianMixture, split_mixture_params
from emts.networks.muzero import MuZeroNet, NetOutput, NetworkConfig, scale_gradient
from emts.utils.io import load_checkpoint, save_checkpoint

# Small but structurally complete networks keep the tests fast.
SMALL = dict(obs_height=32, obs_width=32, downsample_steps=3, hidden_channels=8, state_dim=32, hidden_dim=32,
             support_size=10)


def _net(seed=0, **kw) -> MuZeroNet:
    torch.manual_seed(seed)
    return MuZeroNet(NetworkConfig(**{**SMALL, **kw}))


def _obs(cfg: NetworkConfig, b=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (b, cfg.in_channels, cfg.obs_height, cfg.obs_width), dtype=torch.uint8, generator=g)


def _action(cfg: NetworkConfig, b=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    if cfg.action_kind == "discrete":
        return torch.randint(0, cfg.num_actions, (b,), generator=g)
    return torch.rand(b, cfg.action_dim, generator=g) * 2 - 1


def _randomise_heads(net: MuZeroNet, seed=0):
    """The fused head starts at zero; give it weights so outputs are non-trivial."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        net.pred_out.weight.copy_(torch.randn(net.pred_out.weight.shape, generator=g) * 0.3)
        for blk in net.repr_conv:
            if hasattr(blk, "conv2"):
                blk.conv2.weight.copy_(torch.randn(blk.conv2.weight.shape, generator=g) * 0.05)
    return net


@pytest.mark.parametrize("kind", ["continuous", "discrete"])
def test_default_config_shapes(kind):
    net = MuZeroNet(NetworkConfig(action_kind=kind))
    cfg = net.config
    assert cfg.latent_hw == (6, 6) and cfg.in_channels == 5
    with torch.inference_mode():
        out = net.initial_inference(_obs(cfg, b=3))
        assert isinstance(out, NetOutput)
        p = 3 * (1 + 2 * 3) if kind == "continuous" else 49
        assert out.state.shape == (3, 256) and out.value.shape == (3,) and out.value_logits.shape == (3, 41)
        assert out.reward.shape == (3,) and (out.reward == 0).all() and out.reward_logits is None
        assert out.policy.shape == (3, p) and out.bc_policy is None
        # heads start at zero: value 0, uniform discrete policy
        assert out.value.abs().max() < 1e-5
        nxt = net.recurrent_inference(out.state, _action(cfg, b=3))
        assert nxt.state.shape == (3, 256) and nxt.reward.shape == (3,) and nxt.reward_logits.shape == (3, 41)
        assert nxt.policy.shape == (3, p)
        a, lp = net.sample_children(nxt.policy, 20, torch.Generator().manual_seed(0))
        assert a.shape == ((3, 20, 3) if kind == "continuous" else (3, 20)) and lp.shape == (3, 20)
        assert torch.isfinite(lp).all()


def test_frame_stack_bc_head_and_obs_checks():
    net = _net(frame_stack=4, bc_head=True)
    cfg = net.config
    assert cfg.in_channels == 20
    out = net.initial_inference(_obs(cfg))
    assert out.bc_policy.shape == out.policy.shape
    with pytest.raises(ValueError, match="20, 32, 32"):
        net.initial_inference(torch.zeros(2, 5, 32, 32, dtype=torch.uint8))
    # float input in [0, 1] is the same as uint8 / 255
    obs = _obs(cfg)
    assert torch.allclose(net.represent(obs), net.represent(obs.float() / 255.0), atol=1e-6)


@pytest.mark.parametrize("kind", ["continuous", "discrete"])
def test_recurrent_outputs_consistent(kind):
    net = _randomise_heads(_net(action_kind=kind))
    cfg = net.config
    out = net.initial_inference(_obs(cfg))
    act = _action(cfg)
    nxt = net.recurrent_inference(out.state, act)
    # scalars decode the logits; reward_logits() agrees with the recurrent step
    from emts.networks.support import support_to_scalar

    assert torch.allclose(nxt.value, support_to_scalar(nxt.value_logits), atol=1e-5)
    assert torch.allclose(nxt.reward, support_to_scalar(nxt.reward_logits), atol=1e-5)
    assert torch.allclose(net.reward_logits(out.state, act), nxt.reward_logits)
    pol, vlog, bc = net.prediction(nxt.state)
    assert torch.allclose(pol, nxt.policy) and torch.allclose(vlog, nxt.value_logits) and bc is None
    # LayerNorm'd state
    assert torch.allclose(nxt.state.mean(1), torch.zeros(2), atol=1e-5)
    dist = net.policy_distribution(nxt.policy)
    assert isinstance(dist, TanhGaussianMixture if kind == "continuous" else Categorical)


def test_discrete_embedding_equals_one_hot_linear():
    net = _net(action_kind="discrete")
    s = torch.randn(4, 32)
    a = torch.tensor([0, 5, 48, 5])
    one_hot = F.one_hot(a, 49).float()
    w = torch.cat([net.dyn_in.weight, net.dyn_action.weight.t()], 1)
    ref = F.layer_norm(s + net.dyn_out(F.relu(F.linear(torch.cat([s, one_hot], 1), w))), (32,))
    assert torch.allclose(net.dynamics(s, a), ref, atol=1e-5)


def test_continuous_action_embedding():
    """With ``action_embedding = E`` the action enters g as 2 tanh(W a + b), and at
    initialisation it carries a real share of the first dynamics layer's input (the raw 3-d
    action next to a layer-normed 256-d state carries well under 1 %)."""
    net = _net(action_embedding=16)
    s = F.layer_norm(torch.randn(5, 32), (32,))
    a = torch.rand(5, 3) * 2 - 1
    feats = 2 * torch.tanh(a @ net.dyn_action.weight.t() + net.dyn_action.bias)
    ref = F.layer_norm(s + net.dyn_out(F.relu(net.dyn_in(torch.cat([s, feats], 1)))), (32,))
    assert torch.allclose(net.dynamics(s, a), ref, atol=1e-5)

    def action_share(cfg_kw):
        torch.manual_seed(0)
        n = MuZeroNet(NetworkConfig(**cfg_kw))
        state = F.layer_norm(torch.randn(4096, n.config.state_dim), (n.config.state_dim,))
        act = torch.rand(4096, n.config.action_dim) * 2 - 1
        with torch.no_grad():
            x = act if n.dyn_action is None else 2 * torch.tanh(n.dyn_action(act))
            ws, wa = n.dyn_in.weight[:, :n.config.state_dim], n.dyn_in.weight[:, n.config.state_dim:]
            vs, va = (state @ ws.t()).var(0).mean(), (x @ wa.t()).var(0).mean()
        return float(va / (va + vs))

    assert action_share({}) < 0.01
    assert action_share({"action_embedding": 64}) > 0.2
    with pytest.raises(UserError, match="action_embedding"):
        MuZeroNet(NetworkConfig(action_kind="discrete", action_embedding=8))


def test_speed_input_reaches_the_state_and_is_required():
    net = _randomise_heads(_net(speed_input=True))
    obs = _obs(net.config, b=3)
    with torch.inference_mode():
        slow = net.initial_inference(obs, torch.tensor([0.0, 5.0, 10.0]))
        fast = net.initial_inference(obs, torch.tensor([20.0, 5.0, 10.0]))
    assert not torch.allclose(slow.state[0], fast.state[0]) and torch.equal(slow.state[1:], fast.state[1:])
    with pytest.raises(ValueError, match="speed"):
        net.initial_inference(obs)
    plain = _net()  # without speed_input the speed is ignored
    with torch.inference_mode():
        assert torch.equal(plain.initial_inference(obs).state, plain.initial_inference(obs, torch.ones(3)).state)


def test_progress_input_reaches_the_state_and_is_required():
    net = _randomise_heads(_net(progress_input=True))
    obs = _obs(net.config, b=3)
    early = torch.tensor([[1.0, 1.0], [0.5, 0.5], [0.2, 0.1]])
    late = early.clone()
    late[0, 0] = 0.05  # only root 0's clock moves
    with torch.inference_mode():
        a, b = net.initial_inference(obs, None, early), net.initial_inference(obs, None, late)
    assert not torch.allclose(a.state[0], b.state[0]) and not torch.isclose(a.value[0], b.value[0])
    assert torch.equal(a.state[1:], b.state[1:])
    with pytest.raises(ValueError, match="progress"):
        net.initial_inference(obs)
    plain = _net()  # without progress_input the progress is ignored
    with torch.inference_mode():
        assert torch.equal(plain.initial_inference(obs).state, plain.initial_inference(obs, None, late).state)


def test_policy_parameters_are_bounded():
    net = _net()
    cfg = net.config
    with torch.no_grad():
        net.pred_out.weight.normal_(0, 50.0)  # huge raw outputs
    pol = net.prediction(torch.randn(8, 32) * 10)[0]
    logits, mean, log_std = split_mixture_params(pol, cfg.num_components, cfg.action_dim)
    assert logits.abs().max() <= cfg.logit_bound
    assert mean.abs().max() <= cfg.mean_bound
    assert log_std.min() >= cfg.log_std_min and log_std.max() <= cfg.log_std_max


def test_initial_policy_components_distinct_and_init_std():
    net = _net()
    cfg = net.config
    pol = net.initial_inference(_obs(cfg)).policy
    logits, mean, log_std = split_mixture_params(pol, cfg.num_components, cfg.action_dim)
    assert torch.allclose(log_std, torch.full_like(log_std, cfg.init_log_std), atol=0.1)
    assert (mean[:, 0] - mean[:, 1]).abs().max() > 0.05  # components are not identical
    assert logits.abs().max() < 0.5  # near-uniform weights


def test_minmax_state_norm_and_discriminator_reward():
    net = _randomise_heads(_net(state_norm="minmax", reward_head="discriminator"))
    cfg = net.config
    out = net.initial_inference(_obs(cfg))
    assert out.state.min() >= 0 and out.state.max() <= 1 + 1e-6
    act = _action(cfg)
    nxt = net.recurrent_inference(out.state, act)
    assert nxt.reward_logits.shape == (2, 1)
    assert torch.allclose(nxt.reward, F.softplus(nxt.reward_logits[:, 0]))  # -log(1 - sigmoid(D))
    assert torch.allclose(nxt.reward, -torch.log1p(-torch.sigmoid(nxt.reward_logits[:, 0])), atol=1e-5)
    # the discriminator is differentiable in (s, a) (gradient penalty)
    s = out.state.detach().requires_grad_()
    a = act.clone().requires_grad_()
    g = torch.autograd.grad(net.reward_logits(s, a).sum(), (s, a), create_graph=True)
    assert all(torch.isfinite(t).all() for t in g)


@pytest.mark.parametrize("kind,embed", [("continuous", 0), ("continuous", 16), ("discrete", 0)])
def test_gradients_flow_through_three_step_unroll(kind, embed):
    net = _randomise_heads(_net(action_kind=kind, bc_head=True, action_embedding=embed))
    cfg = net.config
    out = net.initial_inference(_obs(cfg))
    gen = torch.Generator().manual_seed(0)
    loss = -out.value_logits.log_softmax(-1)[:, 0].sum()
    state = out.state
    for k in range(3):
        actions, _ = net.sample_children(out.policy.detach(), 4, gen)
        act = actions[:, 0]
        out = net.recurrent_inference(scale_gradient(state, 0.5), act)
        state = out.state
        loss = loss - out.value_logits.log_softmax(-1)[:, k].sum() - out.reward_logits.log_softmax(-1)[:, k].sum()
        loss = loss - net.policy_log_prob(out.policy, actions).sum() - net.policy_log_prob(out.bc_policy, actions).sum()
    loss.backward()
    for name, p in net.named_parameters():
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all(), name
    # every part of h, g and f receives a signal
    for name in ["repr_conv.0.weight", "repr_fc.weight", "dyn_in.weight", "dyn_out.weight", "pred_hidden.weight",
                 "pred_out.weight"] + (["dyn_action.weight"] if kind == "discrete" or embed else []):
        assert dict(net.named_parameters())[name].grad.abs().sum() > 0, name


def test_scale_gradient():
    x = torch.ones(3, requires_grad=True)
    y = scale_gradient(x, 0.5)
    assert torch.equal(y, x.detach())
    y.sum().backward()
    assert torch.allclose(x.grad, torch.full((3,), 0.5))


# ------------------------------------------------------------------- checkpoints


@pytest.mark.parametrize("kind,embed", [("continuous", 0), ("continuous", 16), ("discrete", 0)])
def test_save_load_round_trip_exact(tmp_path, kind, embed):
    net = _randomise_heads(_net(action_kind=kind, bc_head=True, seed=3, action_embedding=embed))
    path = tmp_path / "net.safetensors"
    net.save(path, {"step": 123, "note": "x"})
    net2, meta = MuZeroNet.load_with_metadata(path, expected=net.config)
    assert meta["step"] == 123 and meta["kind"] == "muzero_net"
    assert net2.config == net.config
    obs, act = _obs(net.config), _action(net.config)
    with torch.inference_mode():
        a, b = net.initial_inference(obs), net2.initial_inference(obs)
        ra, rb = net.recurrent_inference(a.state, act), net2.recurrent_inference(b.state, act)
    for x, y in list(zip(a, b)) + list(zip(ra, rb)):
        assert (x is None and y is None) or torch.equal(x, y)
    assert isinstance(MuZeroNet.load(path), MuZeroNet)


def test_corrupt_and_mismatched_checkpoints(tmp_path):
    net = _net()
    good = tmp_path / "good.safetensors"
    net.save(good)

    garbage = tmp_path / "garbage.safetensors"
    garbage.write_bytes(b"\x00\x01not a checkpoint" * 10)
    with pytest.raises(UserError, match="corrupt"):
        MuZeroNet.load(garbage)

    truncated = tmp_path / "truncated.safetensors"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(UserError):
        MuZeroNet.load(truncated)

    with pytest.raises(UserError, match="not found"):
        MuZeroNet.load(tmp_path / "missing.safetensors")

    # expected config differs
    with pytest.raises(UserError, match="state_dim=32"):
        MuZeroNet.load(good, expected=dataclasses.replace(net.config, state_dim=64))

    tensors, meta = load_checkpoint(good)
    # wrong kind
    other = tmp_path / "vae.safetensors"
    save_checkpoint(other, tensors, {**meta, "kind": "skill_vae"})
    with pytest.raises(UserError, match="muzero_net"):
        MuZeroNet.load(other)
    # config in metadata does not match the tensors
    lying = tmp_path / "lying.safetensors"
    save_checkpoint(lying, tensors, {**meta, "network_config": {**meta["network_config"], "hidden_dim": 64}})
    with pytest.raises(UserError, match="does not match"):
        MuZeroNet.load(lying)
    # invalid / unknown config values
    bad_cfg = tmp_path / "badcfg.safetensors"
    save_checkpoint(bad_cfg, tensors, {**meta, "network_config": {**meta["network_config"], "action_kind": "hybrid"}})
    with pytest.raises(UserError, match="action_kind"):
        MuZeroNet.load(bad_cfg)
    no_cfg = tmp_path / "nocfg.safetensors"
    save_checkpoint(no_cfg, tensors, {k: v for k, v in meta.items() if k != "network_config"})
    with pytest.raises(UserError, match="no network config"):
        MuZeroNet.load(no_cfg)
    # non-finite weights
    nan = tmp_path / "nan.safetensors"
    save_checkpoint(nan, {**tensors, "repr_fc.bias": torch.full_like(tensors["repr_fc.bias"], float("nan"))}, meta)
    with pytest.raises(UserError, match="non-finite"):
        MuZeroNet.load(nan)
    # missing tensor
    missing = tmp_path / "missingtensor.safetensors"
    save_checkpoint(missing, {k: v for k, v in tensors.items() if k != "dyn_out.weight"}, meta)
    with pytest.raises(UserError, match="dyn_out.weight"):
        MuZeroNet.load(missing)


def test_reserved_metadata_rejected(tmp_path):
    with pytest.raises(ValueError, match="reserved"):
        _net().save(tmp_path / "x.safetensors", {"kind": "other"})


def test_config_validation():
    with pytest.raises(UserError, match="action_kind"):
        from_dict(NetworkConfig, {"action_kind": "hybrid"})
    with pytest.raises(UserError, match="log_std"):
        from_dict(NetworkConfig, {"init_log_std": 3.0})
    with pytest.raises(UserError, match="num_components"):
        MuZeroNet(NetworkConfig(num_components=0))
    assert NetworkConfig(obs_height=8, obs_width=8, downsample_steps=6).latent_hw == (1, 1)
    cfg = NetworkConfig(frame_stack=4)
    assert from_dict(NetworkConfig, json.loads(json.dumps(to_dict(cfg)))) == cfg


def test_bench_runs_quickly():
    from emts.networks.bench import bench_config

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # several threads on a busy 2-core machine: many 10x-slow outlier calls
    try:
        res = bench_config(NetworkConfig(**SMALL), k=5, sims=10, quick=True)
    finally:
        torch.set_num_threads(threads)
    assert all(v > 0 for v in res.values())
