import math

import pytest
import torch
import torch.distributions as td

from emts.networks.distributions import (
    Categorical,
    GaussianMixture,
    PolicySpec,
    TanhGaussianMixture,
    policy_distribution,
    policy_log_prob,
    sample_children,
    split_mixture_params,
    tanh_log_det,
)

B, M, D = 4, 3, 3


def _params(dtype=torch.float64, seed=0, b=B, m=M, d=D):
    g = torch.Generator().manual_seed(seed)
    logits = torch.randn(b, m, generator=g, dtype=dtype) * 1.5
    mean = torch.randn(b, m, d, generator=g, dtype=dtype) * 0.8
    log_std = torch.rand(b, m, d, generator=g, dtype=dtype) * 1.5 - 1.5  # std in [0.22, 1]
    return logits, mean, log_std


def _torch_mixture(logits, mean, log_std, squash):
    base = td.MixtureSameFamily(td.Categorical(logits=logits), td.Independent(td.Normal(mean, log_std.exp()), 1))
    if not squash:
        return base
    return td.TransformedDistribution(base, [td.TanhTransform()])


def _flat(logits, mean, log_std):
    return torch.cat([logits, mean.flatten(1), log_std.flatten(1)], 1)


def test_tanh_log_det_matches_naive():
    u = torch.linspace(-5, 5, 101, dtype=torch.float64).view(-1, 1)
    naive = torch.log(1 - torch.tanh(u) ** 2).sum(-1)
    assert torch.allclose(tanh_log_det(u), naive, atol=1e-10)
    big = torch.tensor([[30.0, -30.0]], dtype=torch.float32)
    assert torch.isfinite(tanh_log_det(big)).all()  # naive form gives -inf here


def test_tanh_mixture_log_prob_matches_torch():
    logits, mean, log_std = _params()
    ref = _torch_mixture(logits, mean, log_std, squash=True)
    z = ref.sample((50,)).transpose(0, 1)  # [B, 50, D]
    z = z.clamp(-1 + 1e-9, 1 - 1e-9)
    ours = TanhGaussianMixture(logits, mean, log_std).log_prob(z)
    theirs = ref.log_prob(z.transpose(0, 1)).transpose(0, 1)
    assert ours.shape == (B, 50)
    assert torch.allclose(ours, theirs, rtol=1e-9, atol=1e-8)


def test_plain_mixture_log_prob_matches_torch():
    logits, mean, log_std = _params(seed=1)
    ref = _torch_mixture(logits, mean, log_std, squash=False)
    x = torch.randn(B, 30, D, dtype=torch.float64) * 2
    ours = GaussianMixture(logits, mean, log_std).log_prob(x)
    theirs = ref.log_prob(x.transpose(0, 1)).transpose(0, 1)
    assert torch.allclose(ours, theirs, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("squash", [True, False])
def test_sample_with_log_prob_consistent(squash):
    logits, mean, log_std = _params(seed=2)
    cls = TanhGaussianMixture if squash else GaussianMixture
    dist = cls(logits, mean, log_std)
    z, logp = dist.sample_with_log_prob(64, torch.Generator().manual_seed(3))
    assert z.shape == (B, 64, D) and logp.shape == (B, 64)
    if squash:
        assert (z.abs() < 1).all()
    ref = _torch_mixture(logits, mean, log_std, squash).log_prob(z.transpose(0, 1)).transpose(0, 1)
    assert torch.allclose(logp, ref, rtol=1e-8, atol=1e-7)
    assert torch.allclose(logp, dist.log_prob(z), rtol=1e-8, atol=1e-7)


@pytest.mark.parametrize("squash", [True, False])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_fast_sample_children_equals_distribution(squash, dtype):
    logits, mean, log_std = _params(dtype=dtype, seed=4)
    spec = PolicySpec("continuous", M, D, 0, squash)
    params = _flat(logits, mean, log_std)
    a, lp = sample_children(spec, params, 20, torch.Generator().manual_seed(7))
    cls = TanhGaussianMixture if squash else GaussianMixture
    a2, lp2 = cls(logits, mean, log_std).sample_with_log_prob(20, torch.Generator().manual_seed(7))
    assert a.shape == (B, 20, D) and lp.shape == (B, 20) and a.dtype == dtype
    tol = 1e-9 if dtype == torch.float64 else 1e-4
    assert torch.allclose(a, a2, atol=tol)  # same generator draws
    assert torch.allclose(lp, lp2, rtol=tol, atol=tol)
    assert torch.allclose(policy_log_prob(spec, params, a.to(torch.float64).to(dtype)), lp, rtol=1e-3 if dtype == torch.float32 else 1e-8, atol=1e-3 if dtype == torch.float32 else 1e-8)


def test_split_layout_round_trip():
    logits, mean, log_std = _params()
    l2, m2, s2 = split_mixture_params(_flat(logits, mean, log_std), M, D)
    assert torch.equal(l2, logits) and torch.equal(m2, mean) and torch.equal(s2, log_std)
    dist = policy_distribution(PolicySpec("continuous", M, D), _flat(logits, mean, log_std))
    assert isinstance(dist, TanhGaussianMixture)


def test_sampling_matches_torch_in_distribution():
    logits, mean, log_std = _params(seed=5, b=2)
    n = 40000
    ours = TanhGaussianMixture(logits, mean, log_std).sample(n, torch.Generator().manual_seed(0))
    torch.manual_seed(0)
    ref = _torch_mixture(logits, mean, log_std, True).sample((n,)).transpose(0, 1)
    assert torch.allclose(ours.mean(1), ref.mean(1), atol=0.03)
    assert torch.allclose(ours.std(1), ref.std(1), atol=0.03)
    # fast path too
    fast, _ = sample_children(PolicySpec("continuous", M, D), _flat(logits, mean, log_std), n, torch.Generator().manual_seed(1))
    assert torch.allclose(fast.mean(1), ref.mean(1), atol=0.03)


def test_boundary_log_prob_finite():
    logits, mean, log_std = _params(dtype=torch.float32)
    z = torch.tensor([1.0, -1.0, 0.999999999]).expand(B, 1, D).contiguous()
    assert torch.isfinite(TanhGaussianMixture(logits, mean, log_std).log_prob(z)).all()


@pytest.mark.parametrize("squash", [True, False])
def test_entropy_estimate_and_gradients(squash):
    logits, mean, log_std = (t.requires_grad_() for t in _params(seed=6, b=2))
    cls = TanhGaussianMixture if squash else GaussianMixture
    h = cls(logits, mean, log_std).entropy(n=4000, generator=torch.Generator().manual_seed(0))
    ref_dist = _torch_mixture(logits.detach(), mean.detach(), log_std.detach(), squash)
    torch.manual_seed(1)
    x = ref_dist.sample((40000,))
    if squash:
        x = x.clamp(-1 + 1e-12, 1 - 1e-12)
    h_ref = -ref_dist.log_prob(x).mean(0)
    assert torch.allclose(h.detach(), h_ref, atol=0.05)
    h.sum().backward()
    for t in (logits, mean, log_std):
        assert t.grad is not None and torch.isfinite(t.grad).all() and t.grad.abs().sum() > 0


def test_mean_and_mode_actions():
    logits, mean, log_std = _params()
    dist = TanhGaussianMixture(logits, mean, log_std)
    w = torch.softmax(logits, -1)
    assert torch.allclose(dist.mean_action(), (w.unsqueeze(-1) * torch.tanh(mean)).sum(1))
    best = logits.argmax(-1)
    assert torch.allclose(dist.mode_action(), torch.tanh(mean[torch.arange(B), best]))
    assert torch.allclose(GaussianMixture(logits, mean, log_std).mean_action(), (w.unsqueeze(-1) * mean).sum(1))


def test_bad_shapes_rejected():
    logits, mean, log_std = _params()
    with pytest.raises(ValueError):
        TanhGaussianMixture(logits, mean, log_std[:, :, :2])
    with pytest.raises(ValueError):
        Categorical(torch.zeros(3))


# ------------------------------------------------------------------- categorical


def test_categorical_matches_torch():
    logits = torch.randn(5, 49, dtype=torch.float64)
    cat = Categorical(logits)
    ref = td.Categorical(logits=logits)
    a = torch.randint(0, 49, (5, 7))
    assert torch.allclose(cat.log_prob(a), ref.log_prob(a.T).T)
    assert torch.allclose(cat.log_prob(a[:, 0]), ref.log_prob(a[:, 0]))
    assert torch.allclose(cat.entropy(), ref.entropy())
    s, lp = cat.sample_with_log_prob(1000, torch.Generator().manual_seed(0))
    assert s.shape == (5, 1000) and s.dtype == torch.int64
    assert torch.allclose(lp, ref.log_prob(s.T).T)


def test_categorical_frequencies():
    logits = torch.tensor([[0.0, 1.0, 2.0, -1.0]])
    s = Categorical(logits).sample(50000, torch.Generator().manual_seed(0))
    freq = torch.bincount(s[0], minlength=4).double() / 50000
    assert torch.allclose(freq, torch.softmax(logits[0].double(), -1), atol=0.01)


def test_discrete_sample_children():
    spec = PolicySpec("discrete", num_actions=49)
    logits = torch.randn(3, 49)
    gen = torch.Generator().manual_seed(0)
    a, lp = sample_children(spec, logits, 20, gen)
    assert a.shape == (3, 20) and lp.shape == (3, 20)
    assert all(len(set(row.tolist())) == 20 for row in a)  # distinct without replacement
    assert torch.allclose(lp, torch.log_softmax(logits, -1).gather(1, a))
    a_full, lp_full = sample_children(spec, logits, 49, gen)
    assert torch.equal(a_full, torch.arange(49).expand(3, 49))
    assert torch.allclose(lp_full, torch.log_softmax(logits, -1))
    a_rep, _ = sample_children(spec, logits, 100, gen, replacement=True)
    assert a_rep.shape == (3, 100)


def test_generator_reproducible():
    spec = PolicySpec("continuous", M, D)
    params = _flat(*_params(dtype=torch.float32))
    a1, l1 = sample_children(spec, params, 10, torch.Generator().manual_seed(11))
    a2, l2 = sample_children(spec, params, 10, torch.Generator().manual_seed(11))
    assert torch.equal(a1, a2) and torch.equal(l1, l2)
    assert math.isfinite(l1.sum().item())
