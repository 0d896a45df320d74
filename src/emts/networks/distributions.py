"""Batched policy distributions for the prediction heads.

* :class:`TanhGaussianMixture`: ``z = tanh(u)``, ``u ~ sum_m alpha_m N(mu_m, diag sigma_m^2)``,
  a bounded latent in ``(-1, 1)^D`` (the skill policy of EMTS and the squashed-Gaussian
  Sampled MuZero baseline with ``M = 1``). The density is exact:
  ``log p(z) = log sum_m alpha_m N(u; mu_m, sigma_m) - sum_d log(1 - tanh(u_d)^2)`` with
  ``u = atanh(z)`` and ``log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u))``.
  (LightZero's tree and the authors' fork use ``- log(sum_d (1 - tanh^2))`` instead, which is
  not a density.)
* :class:`GaussianMixture`: the same mixture without squashing.
* :class:`Categorical`: logits over the discrete actions (49 for the MuZero baselines).

All take a leading batch dimension ``B``; samples have shape ``[B, n, ...]``. Sampling takes
an optional ``torch.Generator`` and runs without Python loops over ``B``, ``n`` or ``M``.

Policy heads return *raw tensors* (see :class:`PolicySpec` for the flat layout); the search's
hot path calls :func:`sample_children` on them without building objects, and the learner
builds a distribution with :func:`policy_distribution` when it needs one.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor

LOG2 = math.log(2.0)
HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)
# atanh(1 - 1e-6) ~ 7.25; float32 resolves 1 - 1e-6 (its spacing near 1 is 6e-8).
ATANH_CLIP = 1.0 - 1e-6


def logsumexp(x: Tensor, dim: int = -1) -> Tensor:
    """``torch.logsumexp`` for finite inputs, about 3x cheaper on small CPU tensors."""
    mx = x.amax(dim, keepdim=True)
    return (x - mx).exp_().sum(dim).log_().add_(mx.squeeze(dim))


def tanh_log_det(u: Tensor) -> Tensor:
    """``sum_d log(1 - tanh(u_d)^2)`` over the last dim, stable for large ``|u|``."""
    return (u + F.softplus(-2.0 * u)).sum(-1).mul_(-2.0).add_(2.0 * LOG2 * u.shape[-1])


def safe_atanh(z: Tensor, clip: float = ATANH_CLIP) -> Tensor:
    return torch.atanh(z.clamp(-clip, clip))


def _diag_normal_log_prob(u: Tensor, mean: Tensor, log_std: Tensor) -> Tensor:
    """``log N(u_k; mu_m, sigma_m)`` for every sample/component pair.

    u: [B, n, D]; mean, log_std: [B, M, D] -> [B, n, M]
    """
    diff = (u.unsqueeze(2) - mean.unsqueeze(1)) * torch.exp(-log_std).unsqueeze(1)  # [B, n, M, D]
    norm = log_std.sum(-1) + mean.shape[-1] * HALF_LOG_2PI  # [B, M]
    return -0.5 * diff.square().sum(-1) - norm.unsqueeze(1)


class GaussianMixture:
    """Mixture of ``M`` diagonal Gaussians over ``R^D``, batched.

    logits: [B, M] (unnormalised mixture weights), mean: [B, M, D], log_std: [B, M, D].
    """

    squashed = False

    def __init__(self, logits: Tensor, mean: Tensor, log_std: Tensor):
        if logits.dim() != 2 or mean.dim() != 3 or mean.shape != log_std.shape or mean.shape[:2] != logits.shape:
            raise ValueError(f"mixture shapes: logits [B,M], mean/log_std [B,M,D]; got {tuple(logits.shape)}, "
                             f"{tuple(mean.shape)}, {tuple(log_std.shape)}")
        self.logits = logits
        self.mean = mean
        self.log_std = log_std
        self.log_weights = torch.log_softmax(logits, dim=-1)

    @property
    def batch_size(self) -> int:
        return self.logits.shape[0]

    @property
    def num_components(self) -> int:
        return self.logits.shape[1]

    @property
    def dim(self) -> int:
        return self.mean.shape[-1]

    # -- pre-squash space ---------------------------------------------------------------------
    def _sample_u(self, n: int, generator: torch.Generator | None = None) -> Tensor:
        b, m, d = self.mean.shape
        comp = torch.multinomial(self.log_weights.exp(), n, replacement=True, generator=generator)  # [B, n]
        idx = comp.unsqueeze(-1).expand(b, n, d)
        mu = self.mean.gather(1, idx)
        ls = self.log_std.gather(1, idx)
        noise = torch.randn(b, n, d, generator=generator, dtype=self.mean.dtype, device=self.mean.device)
        return torch.addcmul(mu, ls.exp(), noise)

    def _log_prob_u(self, u: Tensor) -> Tensor:
        """[B, n, D] -> [B, n], mixture log-density in ``u`` space."""
        comp = _diag_normal_log_prob(u, self.mean, self.log_std) + self.log_weights.unsqueeze(1)
        return logsumexp(comp, dim=-1)

    # -- public ---------------------------------------------------------------------------------
    def sample(self, n: int, generator: torch.Generator | None = None) -> Tensor:
        """``n`` samples per batch row: [B, n, D] (not reparameterised through the weights)."""
        return self._sample_u(n, generator)

    def sample_with_log_prob(self, n: int, generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
        """Samples [B, n, D] and their log-densities [B, n] in one pass."""
        u = self._sample_u(n, generator)
        return u, self._log_prob_u(u)

    def log_prob(self, x: Tensor) -> Tensor:
        """Log-density of ``x`` [B, n, D] -> [B, n]."""
        return self._log_prob_u(x)

    def mean_action(self) -> Tensor:
        """Mixture mean ``sum_m alpha_m mu_m``: [B, D]."""
        return (self.log_weights.exp().unsqueeze(-1) * self.mean).sum(1)

    def mode_action(self) -> Tensor:
        """Mean of the heaviest component: [B, D] (a cheap stand-in for the mode)."""
        best = self.logits.argmax(-1)
        return self.mean[torch.arange(self.batch_size, device=best.device), best]

    def _entropy_samples(self, n: int, generator: torch.Generator | None) -> tuple[Tensor, Tensor]:
        """``n`` reparameterised samples from *every* component: u [B, M*n, D], weights [B, M*n]."""
        b, m, d = self.mean.shape
        noise = torch.randn(b, m, n, d, generator=generator, dtype=self.mean.dtype, device=self.mean.device)
        u = self.mean.unsqueeze(2) + self.log_std.exp().unsqueeze(2) * noise  # [B, M, n, D]
        w = (self.log_weights.exp() / n).unsqueeze(-1).expand(b, m, n)
        return u.reshape(b, m * n, d), w.reshape(b, m * n)

    def entropy(self, n: int = 16, generator: torch.Generator | None = None) -> Tensor:
        """Unbiased, differentiable estimate [B] of the entropy.

        ``H = sum_m alpha_m E_{u ~ N_m}[-log p(u)]``, with ``n`` reparameterised draws per
        component (so gradients reach the weights, means and scales).
        """
        u, w = self._entropy_samples(n, generator)
        return -(w * self._log_prob_u(u)).sum(-1)


class TanhGaussianMixture(GaussianMixture):
    """``z = tanh(u)`` with ``u`` a :class:`GaussianMixture`; support ``(-1, 1)^D``."""

    squashed = True

    def sample(self, n: int, generator: torch.Generator | None = None) -> Tensor:
        return torch.tanh(self._sample_u(n, generator))

    def sample_with_log_prob(self, n: int, generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
        """Samples z [B, n, D] and ``log p(z)`` [B, n], computed from the pre-tanh draws (no atanh)."""
        u = self._sample_u(n, generator)
        return torch.tanh(u), self._log_prob_u(u) - tanh_log_det(u)

    def log_prob(self, z: Tensor) -> Tensor:
        """Exact log-density of ``z`` [B, n, D] in ``(-1, 1)^D`` -> [B, n].

        ``z`` is clipped to ``+-(1 - 1e-6)`` before ``atanh``, so points on (or numerically at)
        the boundary get a finite density.
        """
        u = safe_atanh(z)
        return self._log_prob_u(u) - tanh_log_det(u)

    def mean_action(self) -> Tensor:
        """``sum_m alpha_m tanh(mu_m)``: [B, D], inside ``(-1, 1)`` (the exact mean of z has no
        closed form; this is the mixture of component medians)."""
        return (self.log_weights.exp().unsqueeze(-1) * torch.tanh(self.mean)).sum(1)

    def mode_action(self) -> Tensor:
        return torch.tanh(super().mode_action())

    def entropy(self, n: int = 16, generator: torch.Generator | None = None) -> Tensor:
        """Unbiased, differentiable estimate [B] of the entropy of ``z`` (not of ``u``)."""
        u, w = self._entropy_samples(n, generator)
        return -(w * (self._log_prob_u(u) - tanh_log_det(u))).sum(-1)


class Categorical:
    """Batched categorical over ``A`` actions from logits [B, A]."""

    def __init__(self, logits: Tensor):
        if logits.dim() != 2:
            raise ValueError(f"categorical logits must be [B, A], got {tuple(logits.shape)}")
        self.logits = logits
        self.log_probs = torch.log_softmax(logits, dim=-1)

    @property
    def num_actions(self) -> int:
        return self.logits.shape[-1]

    @property
    def probs(self) -> Tensor:
        return self.log_probs.exp()

    def sample(self, n: int, generator: torch.Generator | None = None, *, replacement: bool = True) -> Tensor:
        """Action indices [B, n] (int64). Without replacement, ``n <= A`` distinct actions per row."""
        return torch.multinomial(self.probs, n, replacement=replacement, generator=generator)

    def sample_with_log_prob(self, n: int, generator: torch.Generator | None = None, *,
                             replacement: bool = True) -> tuple[Tensor, Tensor]:
        a = self.sample(n, generator, replacement=replacement)
        return a, self.log_probs.gather(1, a)

    def log_prob(self, actions: Tensor) -> Tensor:
        """``actions`` [B, n] (int64) -> [B, n]; a [B] tensor gives [B]."""
        if actions.dim() == 1:
            return self.log_probs.gather(1, actions.unsqueeze(1)).squeeze(1)
        return self.log_probs.gather(1, actions)

    def entropy(self, n: int = 0, generator: torch.Generator | None = None) -> Tensor:
        """Exact entropy [B] (``n`` and ``generator`` are ignored; same call as the mixtures)."""
        return -(self.log_probs.exp() * self.log_probs).sum(-1)

    def mode_action(self) -> Tensor:
        return self.logits.argmax(-1)


# ------------------------------------------------------------------------------------------------
# Raw-tensor interface used by the networks and the search.


class PolicySpec(NamedTuple):
    """How a flat policy-parameter tensor [B, P] is laid out.

    continuous: ``P = M + 2 M D``: ``[logits (M) | mean (M*D) | log_std (M*D)]``, mean and
    log_std row-major ``[M, D]``; ``squash`` selects tanh (bounded) or plain mixture.
    discrete: ``P = num_actions``, the logits.
    """

    kind: str  # "continuous" | "discrete"
    num_components: int = 1
    action_dim: int = 1
    num_actions: int = 0
    squash: bool = True

    @property
    def param_dim(self) -> int:
        if self.kind == "discrete":
            return self.num_actions
        return self.num_components * (1 + 2 * self.action_dim)


def split_mixture_params(params: Tensor, num_components: int, action_dim: int) -> tuple[Tensor, Tensor, Tensor]:
    """[B, M + 2MD] -> (logits [B, M], mean [B, M, D], log_std [B, M, D]) as views."""
    b = params.shape[0]
    m, d = num_components, action_dim
    logits = params[:, :m]
    ms = params[:, m:].view(b, 2, m, d)
    return logits, ms[:, 0], ms[:, 1]


def policy_distribution(spec: PolicySpec, params: Tensor) -> GaussianMixture | Categorical:
    """Distribution object for a batch of flat policy parameters."""
    if spec.kind == "discrete":
        return Categorical(params)
    logits, mean, log_std = split_mixture_params(params, spec.num_components, spec.action_dim)
    cls = TanhGaussianMixture if spec.squash else GaussianMixture
    return cls(logits, mean, log_std)


def policy_log_prob(spec: PolicySpec, params: Tensor, actions: Tensor) -> Tensor:
    """Log-probability [B, n] of actions [B, n, D] (continuous) or [B, n] long (discrete)."""
    return policy_distribution(spec, params).log_prob(actions)


def sample_children(spec: PolicySpec, params: Tensor, k: int, generator: torch.Generator | None = None, *,
                    replacement: bool = False) -> tuple[Tensor, Tensor]:
    """Draw the ``k`` children of each node in one vectorised call.

    continuous: ``(actions [B, k, D], log_prob [B, k])`` with ``k`` i.i.d. mixture samples.
    discrete: ``(actions [B, k] int64, log_prob [B, k])``; ``replacement=False`` (default)
    gives ``k`` distinct actions (sequential sampling without replacement); with
    ``k >= num_actions`` and no replacement, all actions ``0..A-1`` in order (full expansion).
    """
    if spec.kind == "discrete":
        log_probs = torch.log_softmax(params, dim=-1)
        if not replacement and k >= spec.num_actions:
            b = params.shape[0]
            actions = torch.arange(spec.num_actions, device=params.device).expand(b, spec.num_actions).contiguous()
            return actions, log_probs
        actions = torch.multinomial(log_probs.exp(), k, replacement=replacement, generator=generator)
        return actions, log_probs.gather(1, actions)
    return _sample_mixture_children(params, spec.num_components, spec.action_dim, spec.squash, k, generator)


# 0-d constants: an op with a tensor operand costs ~1 us on small CPU tensors, with a Python
# float ~2 us (scalar wrapping). 0-d tensors broadcast and promote like Python scalars.
_C_LOG_SQRT_HALF = torch.tensor(0.5 * math.log(0.5), dtype=torch.float64)
_C_MINUS_TWO = torch.tensor(-2.0, dtype=torch.float64)
_NORM_CONST: dict[tuple[int, bool], Tensor] = {}


def _norm_const(d: int, squash: bool) -> Tensor:
    c = _NORM_CONST.get((d, squash))
    if c is None:
        c = _NORM_CONST[(d, squash)] = torch.tensor(d * HALF_LOG_2PI + (2.0 * LOG2 * d if squash else 0.0), dtype=torch.float64)
    return c


def _sample_mixture_children(params: Tensor, m: int, d: int, squash: bool, k: int,
                             generator: torch.Generator | None) -> tuple[Tensor, Tensor]:
    # Same maths as (Tanh)GaussianMixture.sample_with_log_prob, in fewer tensor ops (hot path).
    b = params.shape[0]
    log_w = torch.log_softmax(params[:, :m], dim=-1)  # [B, M]
    ms = params[:, m:].view(b, 2, m, d)  # [B, 2, M, D]: mean, log_std
    comp = torch.multinomial(log_w.exp(), k, replacement=True, generator=generator)  # [B, k]
    picked_mean, picked_log_std = ms.gather(2, comp.view(b, 1, k, 1).expand(b, 2, k, d)).unbind(1)  # [B, k, D]
    noise = torch.randn(b, k, d, generator=generator, dtype=params.dtype, device=params.device)
    u = torch.addcmul(picked_mean, picked_log_std.exp(), noise)  # [B, k, D]
    mean, log_std = ms.unbind(1)  # [B, M, D]
    inv_std = torch.sub(_C_LOG_SQRT_HALF, log_std).exp_()  # sqrt(1/2) / sigma
    diff = (u.unsqueeze(2) - mean.unsqueeze(1)) * inv_std.unsqueeze(1)  # [B, k, M, D]
    # log alpha_m - sum_d log sigma_md - D/2 log 2pi (- 2 D log 2, the constant of the tanh term)
    const = log_w - log_std.sum(-1) - _norm_const(d, squash)  # [B, M]
    logp = logsumexp(const.unsqueeze(1) - (diff * diff).sum(-1), dim=-1)  # [B, k]
    if squash:
        # - sum_d log(1 - tanh^2 u) = - 2 D log 2 + 2 sum_d (u + softplus(-2u)); constant folded above
        corr = (u + F.softplus(u * _C_MINUS_TWO)).sum(-1)
        return torch.tanh(u), torch.add(logp, corr, alpha=2.0)
    return u, logp


__all__ = [
    "GaussianMixture", "TanhGaussianMixture", "Categorical", "PolicySpec", "split_mixture_params",
    "policy_distribution", "policy_log_prob", "sample_children", "tanh_log_det", "safe_atanh",
]
