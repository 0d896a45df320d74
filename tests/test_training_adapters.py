"""Root prior / sampling composition, action adapters, the fast mixture sampler, the loss."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from emts.networks.muzero import MuZeroNet, NetworkConfig
from emts.observation import Observation, batched
from emts.search import SearchSettings, masked_softmax
from emts.training.adapters import DISCRETE_LEVELS, RootParams, root_prior, sample_mixture
from emts.training.algorithms import make_adapter
from emts.training.components import BoxGaussianExperts, RampControlDecoder
from emts.training.toy import TOY_NETWORK

# K = 3 children, N = 2 experts: densities at the children
F = np.array([[0.5, 1.0, 2.0]])
E = np.array([[[2.0, 0.1, 0.1], [0.2, 1.0, 0.1]]])


def test_root_prior_composition_hand_computed():
    gamma, alpha = 0.4, 0.3
    p_adj = gamma * E.max(1) + (1 - gamma) * F  # [1.1, 1.0, 1.24]
    beta = alpha * E.mean(1) + (1 - alpha) * F  # [0.68, 0.865, 1.43]
    np.testing.assert_allclose(p_adj, [[1.1, 1.0, 1.24]])
    np.testing.assert_allclose(beta, [[0.68, 0.865, 1.43]])
    corrected = masked_softmax(root_prior(np.log(F), np.log(E), RootParams(alpha, gamma, "sampled_muzero")))
    np.testing.assert_allclose(corrected, (p_adj / beta) / (p_adj / beta).sum(), rtol=1e-9)
    raw = masked_softmax(root_prior(np.log(F), np.log(E), RootParams(alpha, gamma, "none")))
    np.testing.assert_allclose(raw, p_adj / p_adj.sum(), rtol=1e-9)
    # no experts in sampling or prior: Sampled MuZero's uniform prior over samples from f
    uniform = masked_softmax(root_prior(np.log(F), np.log(E), RootParams(0.0, 0.0, "sampled_muzero")))
    np.testing.assert_allclose(uniform, [[1 / 3] * 3])
    # normalised terms: gamma mixes two distributions over the K children
    norm = masked_softmax(root_prior(np.log(F), np.log(E), RootParams(alpha, gamma, "none", normalize_terms=True)))
    mx = E.max(1)
    np.testing.assert_allclose(norm, gamma * mx / mx.sum() + (1 - gamma) * F / F.sum(), rtol=1e-9)


class FixedExperts(BoxGaussianExperts):
    def __init__(self, latents):
        super().__init__(std=(0.2, 0.3), latent_dim=3)
        self._l = torch.tensor(latents, dtype=torch.float32)

    def latents(self, obs, speed=None):
        return self._l.expand(obs.shape[0], -1, -1).clone()


def _emts(alpha=0.5, gamma=0.5):
    experts = FixedExperts([[0.5, 0.0, 0.0], [-0.5, 0.5, 0.0]])
    adapter = make_adapter("emts", RampControlDecoder(), experts)
    torch.manual_seed(0)
    net = MuZeroNet(adapter.network_config(NetworkConfig(**TOY_NETWORK)))
    return adapter, net, experts, RootParams(alpha, gamma)


@pytest.mark.parametrize("space", ["latent", "pre_squash"])
def test_emts_root_children_sources_prior_and_expert_density(space):
    adapter, net, experts, params = _emts(alpha=0.5, gamma=0.3)
    params = params._replace(density_space=space)
    obs = torch.zeros(64, 1, 8, 8, dtype=torch.uint8)
    with torch.inference_mode():
        out = net.initial_inference(obs)
        kids = adapter.root_children(net, out, Observation(obs, torch.zeros(64)), 20, torch.Generator().manual_seed(0), np.random.default_rng(0), params)
        z = torch.from_numpy(kids.actions)
        log_f = net.policy_log_prob(out.policy, z).double().numpy()
        log_e = experts.log_density(z, experts.latents(obs)).double().numpy()
    if space == "pre_squash":  # densities of u = atanh(z): the box density times prod (1 - z^2)
        jac = np.log1p(-kids.actions.astype(np.float64) ** 2).sum(-1)
        log_f, log_e = log_f + jac, log_e + jac[:, None]
    assert kids.actions.shape == (64, 20, 3) and np.abs(kids.actions).max() < 1
    sampled = kids.source[:, 2:]
    assert 0.4 < (sampled >= 0).mean() < 0.6  # alpha = 0.5 of the sampled children come from the experts
    np.testing.assert_allclose(kids.prior_logits, root_prior(log_f, log_e, params), rtol=1e-6)
    # p_ME with uniform weights m_n = 1/2
    np.testing.assert_allclose(kids.log_p_me, np.logaddexp(log_e[:, 0], log_e[:, 1]) - math.log(2), rtol=1e-5)
    np.testing.assert_allclose(kids.expert_latents[0], [[0.5, 0, 0], [-0.5, 0.5, 0]])
    for alpha, want in ((0.0, False), (1.0, True)):
        with torch.inference_mode():
            k2 = adapter.root_children(net, out, Observation(obs, torch.zeros(64)), 20, torch.Generator(), np.random.default_rng(1), params._replace(alpha=alpha))
        assert ((k2.source[:, 2:] >= 0).all() if want else (k2.source[:, 2:] == -1).all())


def test_tanh_log_det_turns_the_network_box_density_into_its_pre_squash_mixture():
    # the adapter's pre-squash densities: log p_u(atanh z) = log p_z(z) + tanh_log_det(atanh z)
    from emts.networks.distributions import safe_atanh, split_mixture_params, tanh_log_det

    torch.manual_seed(3)
    net = MuZeroNet(NetworkConfig(**{**TOY_NETWORK, "action_kind": "continuous", "action_dim": 3, "squash": True}))
    with torch.inference_mode():
        policy = net.initial_inference(torch.randint(0, 255, (2, 1, 8, 8), dtype=torch.uint8)).policy
        z, _ = net.sample_children(policy, 50, torch.Generator().manual_seed(0))
        log_box = net.policy_log_prob(policy, z).double().numpy()
    logits, mean, log_std = split_mixture_params(policy.double(), net.config.num_components, 3)
    mix = torch.distributions.MixtureSameFamily(
        torch.distributions.Categorical(logits=logits),
        torch.distributions.Independent(torch.distributions.Normal(mean, log_std.exp()), 1))
    u = torch.atanh(z.double()).transpose(0, 1)  # [K, B, d]
    want = mix.log_prob(u).transpose(0, 1).numpy()
    log_u = log_box + tanh_log_det(safe_atanh(z.double())).numpy()
    np.testing.assert_allclose(log_u, want, rtol=1e-4, atol=1e-4)


class WideSquashedExperts:
    """Two experts with the shipped encoders' density family and a wide spread (1.0 > 1/sqrt(2)):
    on the box their densities peak at the box edges, not at their latents."""

    num_experts, latent_dim = 2, 3

    def __init__(self):
        self._l = torch.tensor([[0.3, 0.0, 0.0], [-0.2, 0.2, 0.0]])
        self.sigma = torch.ones(2, 3)

    def latents(self, obs, speed=None):
        return self._l.expand(obs.shape[0], -1, -1).clone()

    def log_density(self, z, latents):
        from emts.experts.encoder import squashed_log_density

        return squashed_log_density(z[:, None], latents[:, :, None], self.sigma[None, :, None])

    def sample(self, latents, n, generator=None):
        eps = torch.randn((*latents.shape[:2], n, latents.shape[2]), generator=generator)
        return torch.tanh(torch.atanh(latents)[:, :, None] + eps * self.sigma[None, :, None]).clamp(-0.999, 0.999)


@pytest.mark.parametrize("space, expert_first", [("pre_squash", True), ("latent", False)])
def test_expert_boost_ranks_the_expert_latent_first_only_in_pre_squash_space(space, expert_first):
    experts = WideSquashedExperts()
    adapter = make_adapter("emts", RampControlDecoder(), experts)
    torch.manual_seed(0)
    net = MuZeroNet(adapter.network_config(NetworkConfig(**TOY_NETWORK)))
    params = RootParams(alpha=1.0, gamma=1.0, density_space=space)  # P_adj = max_n pi_n
    obs = torch.zeros(32, 1, 8, 8, dtype=torch.uint8)
    with torch.inference_mode():
        out = net.initial_inference(obs)
        kids = adapter.root_children(net, out, Observation(obs, torch.zeros(32)), 20, torch.Generator().manual_seed(0),
                                     np.random.default_rng(0), params)
    top = kids.actions[np.arange(32), np.argmax(kids.prior_logits, 1)]  # [32, d]
    nearest = np.linalg.norm(top[:, None] - kids.expert_latents, axis=-1).min(-1)  # [32]
    if expert_first:  # each expert's own latent is its density's peak: the top child lies near one
        assert np.median(nearest) < 0.5 and np.abs(top).max(-1).max() < 0.99
    else:  # on the box the most extreme sampled skill wins
        assert np.abs(top).max(-1).min() > 0.9


def test_box_gaussian_expert_density_is_normalised_and_matches_samples():
    experts = FixedExperts([[0.9, -0.5, 0.0], [0.0, 0.0, 0.0]])
    lat = experts.latents(torch.zeros(1, 1, 8, 8))
    # integrate over a grid of the box: mass 1 for each expert (truncation handled)
    g = torch.linspace(-1 + 1 / 60, 1 - 1 / 60, 60)
    grid = torch.stack(torch.meshgrid(g, g, g, indexing="ij"), -1).reshape(1, -1, 3)
    dens = experts.log_density(grid, lat).exp()  # [1, 2, G]
    np.testing.assert_allclose(dens.sum(-1).numpy() * (2 / 60) ** 3, [[1.0, 1.0]], atol=0.02)
    s = experts.sample(lat, 20000, torch.Generator().manual_seed(0))  # [1, 2, n, 3]
    assert s.abs().max() < 1
    np.testing.assert_allclose(s[0, 1].mean(0).numpy(), [0, 0, 0], atol=0.02)
    assert s[0, 0, :, 0].mean() < 0.9  # truncation at +1 pulls the mean inside


def test_fast_mixture_sampler_matches_the_network_sampler():
    torch.manual_seed(1)
    net = MuZeroNet(NetworkConfig(**TOY_NETWORK))
    with torch.inference_mode():
        policy = net.initial_inference(torch.randint(0, 255, (2, 1, 8, 8), dtype=torch.uint8)).policy
        a = sample_mixture(policy, 3, 3, 40000, torch.Generator().manual_seed(0))
        b, _ = net.sample_children(policy, 40000, torch.Generator().manual_seed(1))
    np.testing.assert_allclose(a.mean(1).numpy(), b.mean(1).numpy(), atol=0.02)
    np.testing.assert_allclose(a.std(1).numpy(), b.std(1).numpy(), atol=0.02)


@pytest.mark.parametrize("algo, k", [("muzero", 49), ("smz-discrete", 20), ("smz-continuous", 20)])
def test_baseline_adapters_expand_and_map_actions(algo, k):
    adapter = make_adapter(algo)
    net = MuZeroNet(adapter.network_config(NetworkConfig(**TOY_NETWORK)))
    kk = adapter.num_children(20)
    assert kk == k
    with torch.inference_mode():
        out = net.initial_inference(torch.zeros(4, 1, 8, 8, dtype=torch.uint8))
        actions, logits, valid = adapter.expand(net, out, kk, torch.Generator().manual_seed(0))
    assert actions.shape == (4, k, adapter.action_width)
    prior = masked_softmax(logits, valid)
    np.testing.assert_allclose(prior.sum(-1), 1.0)
    if algo == "smz-discrete":
        # beta_hat: count / K on the first copy of each distinct action, duplicates invalid
        ids = actions[0, :, 0].astype(int)
        for a in np.unique(ids):
            first = np.flatnonzero(ids == a)[0]
            assert prior[0, first] == pytest.approx((ids == a).sum() / k)
    if algo == "muzero":
        np.testing.assert_array_equal(actions[0, :, 0], np.arange(49))
    env = adapter.env_actions(actions[:, 0], np.zeros(4))
    assert env.shape == (4, 2) and np.abs(env).max() <= 1
    if algo != "smz-continuous":
        np.testing.assert_allclose(adapter.env_actions(np.array([[0.0], [48.0], [10.0]]), np.zeros(3)),
                                   [[-1, -1], [1, 1], [DISCRETE_LEVELS[1], DISCRETE_LEVELS[3]]])


def test_actor_plans_decoded_skills_and_priors_reach_the_search():
    from emts.training.actor import ActParams, Actor

    adapter, net, experts, params = _emts(alpha=1.0, gamma=1.0)
    actor = Actor(net, adapter, SearchSettings(num_simulations=30, num_samples=8, root_exploration_fraction=0.0))
    plan = actor.plan(batched(np.zeros((3, 1, 8, 8), np.uint8), [0.0, 5.0, 9.0]), ActParams(params, 0.0, False))
    assert plan.env_actions.shape == (3, 10, 2)
    assert plan.visits.sum(1).tolist() == [30, 30, 30]
    np.testing.assert_allclose(plan.env_actions[:, :, 0], np.repeat(plan.action[:, :1], 10, 1), rtol=1e-6)
    # with an untrained value (all Q equal) the visits follow the prior: the most visited child
    # has the largest prior; gamma = 1: the prior is max_n pi_n / beta
    z = torch.from_numpy(plan.children)
    logits = root_prior(np.zeros((3, 8)), experts.log_density(z, experts.latents(torch.zeros(3, 1, 8, 8))).double().numpy(),
                        params)
    assert (np.argmax(plan.visits, 1) == np.argmax(logits, 1)).mean() >= 2 / 3


def test_primitive_latents_decode_to_straight_speed_profiles():
    """With the ramp stand-in decoder (z = (throttle, steer_0, steer_T)) the primitives are known:
    throttle z_0 = the target, both steers 0; the table answers with the nearest grid speed."""
    from emts.training.primitives import TARGET_THROTTLES, PrimitiveLatents

    adapter = make_adapter("emts", RampControlDecoder(), FixedExperts([[0.5, 0.0, 0.0], [-0.5, 0.5, 0.0]]))
    table = PrimitiveLatents(adapter.env_actions, 3, max_speed=10.0, speed_step=2.0)
    lat = table.latents(np.array([0.0, 4.9, 30.0]))  # rows 0, 2 (4 m/s) and the last (10 m/s)
    assert lat.shape == (3, len(TARGET_THROTTLES), 3)
    # 20 000 random candidates: close, not exact (the targets are 0.4 or more apart)
    np.testing.assert_allclose(lat[:, :, 0], np.broadcast_to(TARGET_THROTTLES, (3, 4)), atol=0.1)
    assert np.abs(lat[:, :, 1:]).max() < 0.03
    acts = adapter.env_actions(lat[0], np.zeros(4))
    np.testing.assert_allclose(acts[:, :, 0].mean(1), TARGET_THROTTLES, atol=0.1)
    # other targets (a gentle brake): the adapter builds and caches one table per target set
    gentle = adapter.primitives((-0.15, 0.3))
    assert gentle is adapter.primitives((-0.15, 0.3)) and gentle is not adapter.primitives()
    np.testing.assert_allclose(gentle.latents(np.array([5.0]))[0, :, 0], [-0.15, 0.3], atol=0.1)


def test_primitive_throttles_are_validated():
    from emts.config import from_dict
    from emts.errors import UserError
    from emts.training.config import TrainConfig

    for bad in ([], [-1.5], [0.1] * 5):
        with pytest.raises(UserError, match="primitive_throttles"):
            from_dict(TrainConfig, {"experts": {"primitive_throttles": bad}}).validate()


@pytest.mark.parametrize("m", [3, 4])
def test_primitive_children_fill_the_last_root_slots(m):
    adapter, net, experts, params = _emts(alpha=0.5, gamma=0.3)
    params = params._replace(primitive_children=m)
    obs, speeds = torch.zeros(2, 1, 8, 8, dtype=torch.uint8), torch.tensor([3.0, 8.0])
    with torch.inference_mode():
        out = net.initial_inference(obs)
        kids = adapter.root_children(net, out, Observation(obs, speeds), 8, torch.Generator().manual_seed(0),
                                     np.random.default_rng(0), params)
    np.testing.assert_array_equal(kids.source[:, -m:], -2)
    np.testing.assert_allclose(kids.actions[:, -m:], adapter.primitives().latents(speeds.numpy())[:, :m])
    assert (kids.source[:, :-m] != -2).all() and np.isfinite(kids.prior_logits).all()
    # with a reserved share the primitives hold exactly that mass, the others keep their ratios
    with torch.inference_mode():
        shared = adapter.root_children(net, out, Observation(obs, speeds), 8, torch.Generator().manual_seed(0),
                                       np.random.default_rng(0), params._replace(primitive_prior_share=0.25))
    np.testing.assert_array_equal(shared.actions, kids.actions)
    p, q = (np.exp(x - x.max(1, keepdims=True)) for x in (shared.prior_logits, kids.prior_logits))
    p, q = p / p.sum(1, keepdims=True), q / q.sum(1, keepdims=True)
    np.testing.assert_allclose(p[:, -m:], 0.25 / m)
    np.testing.assert_allclose(p[:, :-m] / p[:, :-m].sum(1, keepdims=True), q[:, :-m] / q[:, :-m].sum(1, keepdims=True))


def test_expert_children_are_the_intentions_in_the_first_slots_with_primitives_last():
    """``expert_children``: slots 0..N-1 hold the experts' latents exactly (source n), the
    primitives keep the last M slots, the draws fill the middle; with the untrained network's
    wide f and gamma > 0 the intentions carry the largest prior."""
    adapter, net, experts, params = _emts(alpha=0.5, gamma=0.5)
    params = params._replace(expert_children=True, primitive_children=2)
    obs, speeds = torch.zeros(3, 1, 8, 8, dtype=torch.uint8), torch.tensor([3.0, 5.0, 8.0])
    with torch.inference_mode():
        kids = adapter.root_children(net, net.initial_inference(obs), Observation(obs, speeds), 8,
                                     torch.Generator().manual_seed(0), np.random.default_rng(0), params)
    np.testing.assert_allclose(kids.actions[:, :2], experts.latents(obs, speeds).numpy(), atol=1e-6)
    np.testing.assert_array_equal(kids.source[:, :2], [[0, 1]] * 3)
    np.testing.assert_array_equal(kids.source[:, -2:], -2)
    assert set(np.unique(kids.source[:, 2:-2])) <= {-1, 0, 1}
    assert (kids.prior_logits[:, :2].max(1) >= kids.prior_logits[:, 2:].max(1)).all()
    with pytest.raises(ValueError, match="latents"):
        from emts.search import emts_root

        emts_root.root_children(np.zeros((1, 4, 3)), np.zeros((1, 2, 4, 3)), params, np.random.default_rng(0))


@pytest.mark.parametrize("space", ["latent", "pre_squash"])
def test_equal_peaks_give_each_intention_its_weight_whatever_its_spread(space):
    """The experts' spreads differ (0.2 and 0.3): with raw densities the narrower expert's
    latent has the larger prior; with ``equal_peaks`` each expert's density is divided by its
    peak, so at gamma = 1 an expert child's prior is its weight m_n / max m (the other expert's
    term is far smaller there: the latents are 1.1 apart)."""
    adapter, net, experts, params = _emts(alpha=0.5, gamma=1.0)
    params = params._replace(expert_children=True, density_space=space)
    obs, speeds = torch.zeros(2, 1, 8, 8, dtype=torch.uint8), torch.tensor([3.0, 8.0])

    def prior(p):
        with torch.inference_mode():
            return adapter.root_children(net, net.initial_inference(obs), Observation(obs, speeds), 8,
                                         torch.Generator().manual_seed(0), np.random.default_rng(0), p).prior_logits

    raw = prior(params)
    assert (raw[:, 0] > raw[:, 1] + 0.5).all()  # log(0.3 / 0.2) * 3 dims ~ 1.2 in favour of the narrower expert
    np.testing.assert_allclose(prior(params._replace(equal_peaks=True))[:, :2], 0.0, atol=1e-9)
    weighted = prior(params._replace(equal_peaks=True, expert_weights=(0.25, 1.0)))
    np.testing.assert_allclose(weighted[:, :2], [[math.log(0.25), 0.0]] * 2, atol=1e-9)
    assert (weighted[:, 2:] <= 1e-9).all()  # no draw beats the peak


def test_a_stopped_car_gets_no_braking_primitives():
    """Below ``primitive_stop_speed`` the braking primitives (hard brake, brake) are copies of
    "hold" and are left out; a moving car keeps all four; the search never visits a left-out child."""
    from emts.training.actor import ActParams, Actor

    adapter, net, experts, params = _emts(alpha=0.5, gamma=0.3)
    params = params._replace(primitive_children=4, primitive_prior_share=0.4, primitive_stop_speed=1.0)
    obs, speeds = torch.zeros(3, 1, 8, 8, dtype=torch.uint8), torch.tensor([0.3, 0.999, 8.0])
    with torch.inference_mode():
        kids = adapter.root_children(net, net.initial_inference(obs), Observation(obs, speeds), 8, torch.Generator().manual_seed(0),
                                     np.random.default_rng(0), params)
    # slots 4-7: hard brake (-0.8), hold (0), brake (-0.4), accelerate (0.5)
    np.testing.assert_array_equal(kids.valid[:, 4:], [[False, True, False, True]] * 2 + [[True] * 4])
    assert kids.valid[:, :4].all()
    actor = Actor(net, adapter, SearchSettings(num_simulations=40, num_samples=8, root_exploration_fraction=0.0))
    plan = actor.plan(batched(obs.numpy(), speeds.numpy()), ActParams(params, 1.0, False))
    assert (plan.visits[~kids.valid] == 0).all() and not plan.valid[:2, [4, 6]].any() and plan.valid[2].all()
    assert plan.visits.sum(1).tolist() == [40, 40, 40]


@pytest.mark.parametrize("fraction", [0.0, 0.3, 1.0])
def test_explore_children_swaps_the_stated_share_uniformly_over_valid_children(fraction):
    from emts.training.actor import explore_children

    rng = np.random.default_rng(0)
    b, k = 20000, 5
    valid = np.ones((b, k), bool)
    valid[:, 3:] = False  # children 3, 4 invalid (e.g. merged duplicates)
    idx = np.zeros(b, np.int64)
    out = explore_children(idx, valid, fraction, rng)
    assert valid[np.arange(b), out].all()
    assert out is idx or (idx == 0).all()  # the input is not modified
    # a swapped row lands on each of the 3 valid children with probability 1/3, so child 0
    # keeps 1 - 2f/3 of the rows and children 1, 2 get f/3 each
    share = np.bincount(out, minlength=k) / b
    np.testing.assert_allclose(share[:3], [1 - 2 * fraction / 3, fraction / 3, fraction / 3], atol=0.015)


def test_actor_executes_random_children_only_when_asked():
    from emts.training.actor import ActParams, Actor

    adapter, net, _, params = _emts(alpha=1.0, gamma=1.0)
    obs, speeds = np.zeros((64, 1, 8, 8), np.uint8), np.full(64, 5.0)
    greedy = Actor(net, adapter, SearchSettings(num_simulations=30, num_samples=8, root_exploration_fraction=0.0))
    plan = greedy.plan(batched(obs, speeds), ActParams(params, 0.0, False))
    most = plan.visits.argmax(1)
    assert (plan.child_index == most).mean() > 0.9  # greedy (ties aside) picks the most visited
    explorer = Actor(net, adapter, SearchSettings(num_simulations=30, num_samples=8, root_exploration_fraction=0.0))
    plan = explorer.plan(batched(obs, speeds), ActParams(params, 0.0, False, random_child=1.0))
    assert (plan.child_index != plan.visits.argmax(1)).mean() > 0.5  # 7 of 8 draws miss the favourite
    np.testing.assert_array_equal(plan.action, plan.children[np.arange(64), plan.child_index])


def test_policy_loss_and_unroll_loss_hand_checks():
    from emts.training.losses import policy_loss, scalar_loss

    log_q = torch.log(torch.tensor([[0.5, 0.25, 0.25]]))
    target = torch.tensor([[0.5, 0.5, 0.0]])
    assert float(policy_loss(log_q, target, torch.ones(1))) == pytest.approx(-(0.5 * math.log(0.5) + 0.5 * math.log(0.25)))
    # -inf log-density at a child with no target mass does not poison the loss
    log_q = torch.tensor([[math.log(0.5), -math.inf, math.log(0.5)]])
    assert math.isfinite(float(policy_loss(log_q, torch.tensor([[0.5, 0.0, 0.5]]), torch.ones(1))))
    logits = torch.zeros(2, 41)
    assert float(scalar_loss(logits, torch.zeros(2), torch.tensor([1.0, 0.0]))) == pytest.approx(math.log(41) / 2)


@pytest.mark.parametrize("info, expected", [
    ({"time_left": 0.25, "route_completion": 0.6}, [0.25, 0.4]),
    ({}, [1.0, 1.0]),  # an env that reports neither: a full clock, the whole route left
    ({"time_left": -0.1, "route_completion": 1.3}, [0.0, 0.0]),  # clipped to [0, 1]
])
def test_progress_features_from_env_info(info, expected):
    from emts.observation import progress_of

    out = progress_of(info)
    assert out.dtype == np.float32 and out.shape == (2,)
    np.testing.assert_allclose(out, expected, atol=1e-7)


def test_shipped_encoder_paths_resolve_outside_the_checkout(tmp_path, monkeypatch):
    from emts.training.components import resolve_package_path

    rel = "src/emts/assets/experts/dagger/expert-normal.safetensors"
    monkeypatch.chdir(tmp_path)  # no src/ here: the installed package's copy is used
    found = resolve_package_path(rel)
    assert found.is_file() and found.parts[-4:] == ("assets", "experts", "dagger", "expert-normal.safetensors")
    assert not resolve_package_path("src/emts/assets/experts/none.safetensors").exists()
    (tmp_path / "mine.safetensors").write_bytes(b"x")
    assert resolve_package_path("mine.safetensors") == tmp_path.joinpath("mine.safetensors").relative_to(tmp_path)


def test_consistency_loss_hand_checks_and_no_gradient_into_its_target():
    """-cos(predicted state, representation of the observation then seen), masked over the unroll:
    -1 where they coincide, +1 where opposite, steps past the end ignored; the target is a constant."""
    from emts.networks.muzero import NetOutput
    from emts.training.losses import StepOutputs, TorchBatch, consistency_loss

    torch.manual_seed(0)
    net = MuZeroNet(NetworkConfig(**TOY_NETWORK, action_dim=2))
    b, j = 4, 2
    image = torch.randint(0, 256, (b, j, 1, 8, 8), dtype=torch.uint8)
    with torch.no_grad():
        target = net.represent(Observation(image.view(b * j, 1, 8, 8))).view(b, j, -1)

    def outputs(states):
        return StepOutputs([None] + [NetOutput(s, None, None, None, None, None, None) for s in states])

    def batch(mask):
        return TorchBatch(None, None, None, None, None, None, None, None, None, None,
                          Observation(image), torch.tensor(mask, dtype=torch.float32))

    full = [[1.0, 1.0]] * b
    same = outputs([target[:, 0].clone(), 3.0 * target[:, 1]])  # cosine ignores the scale
    assert float(consistency_loss(net, batch(full), same)) == pytest.approx(-1.0, abs=1e-5)
    opposite = outputs([-target[:, 0], -target[:, 1]])
    assert float(consistency_loss(net, batch(full), opposite)) == pytest.approx(1.0, abs=1e-5)
    # step 2 opposite but past the end everywhere: only step 1 (identical) counts
    mixed = outputs([target[:, 0].clone(), -target[:, 1]])
    assert float(consistency_loss(net, batch([[1.0, 0.0]] * b), mixed)) == pytest.approx(-1.0, abs=1e-5)
    assert float(consistency_loss(net, batch(full), mixed)) == pytest.approx(0.0, abs=1e-5)
    pred = torch.randn(b, target.shape[-1], requires_grad=True)
    loss = consistency_loss(net, batch([[1.0, 0.0]] * b), outputs([pred, pred]))
    loss.backward()
    assert pred.grad is not None and float(pred.grad.abs().sum()) > 0
    assert all(p.grad is None for p in net.parameters())  # nothing flows into the representation target


def test_expert_aux_loss_hand_computed_and_zero_at_the_experts_latents():
    """experts.aux_loss_weight's term (the authors' fork): mean over components m < min(M, N) of
    |tanh(mean_m) - latent_m|^2, masked over the batch (divided by B, as every MuZero loss here);
    it vanishes where each component's squashed mean is its expert's latent, and a gradient step
    on it moves the means towards the latents."""
    from emts.training.losses import expert_aux_loss

    b, m, d = 3, 3, 2
    means = torch.tensor([[[0.0, 0.0], [1.0, -1.0], [0.5, 0.5]],
                          [[0.2, 0.1], [0.0, 0.3], [2.0, 2.0]],
                          [[9.0, 9.0], [9.0, 9.0], [9.0, 9.0]]])  # [B, M, D], pre-squash
    latents = torch.tensor([[[0.5, 0.0], [0.0, 0.0]],
                            [[0.0, 0.0], [0.0, 0.0]],
                            [[0.0, 0.0], [0.0, 0.0]]])  # N = 2 experts: component 3 is free
    policy = torch.cat([torch.zeros(b, m), means.reshape(b, -1), torch.zeros(b, m * d)], dim=1)
    mask = torch.tensor([1.0, 1.0, 0.0])  # the third row is past the episode's end
    t = math.tanh
    row0 = ((t(0.0) - 0.5) ** 2 + 0.0 + (t(1.0) ** 2 + t(-1.0) ** 2)) / 2
    row1 = ((t(0.2) ** 2 + t(0.1) ** 2) + (t(0.0) ** 2 + t(0.3) ** 2)) / 2
    got = expert_aux_loss(policy, latents, m, d, mask)
    assert float(got) == pytest.approx((row0 + row1) / 3, rel=1e-6)
    at_latents = policy.clone()
    at_latents[:, m:m + 2 * d] = torch.atanh(latents.clamp(-0.999, 0.999)).reshape(b, -1)
    assert float(expert_aux_loss(at_latents, latents, m, d, torch.ones(b))) == pytest.approx(0.0, abs=1e-10)
    p = policy.clone().requires_grad_(True)
    loss = expert_aux_loss(p, latents, m, d, mask)
    loss.backward()
    assert float(p.grad[:, :m].abs().sum()) == 0.0 and float(p.grad[:, m + 2 * d:].abs().sum()) == 0.0  # logits, 3rd mean, stds
    assert float(p.grad[2].abs().sum()) == 0.0  # masked row
    stepped = (p - 0.5 * p.grad).detach()
    assert float(expert_aux_loss(stepped, latents, m, d, mask)) < float(loss.detach())
