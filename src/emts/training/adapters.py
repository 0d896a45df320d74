"""Action adapters: what a tree child is, how children are drawn, how a decision reaches the env.

One trainer, one actor, one learner serve EMTS and the baselines; an adapter is the only
algorithm-specific piece of acting and of the policy loss:

============== ===================== =========== ======================================
algo           child action (A)      T per dec.  children / prior
============== ===================== =========== ======================================
emts           latent skill z (d)    10 (skill)  root: K from ``alpha mean_n pi_n + (1-alpha) f``,
                                                 prior ``P_adj`` (+ Sampled-MuZero correction);
                                                 inner: K from f, uniform prior (beta = pi)
smz-continuous [throttle, steer] (2) 1           K from a tanh-Gaussian pi, uniform prior
smz-discrete   index of 49 (1)       1           K with replacement from pi, prior beta_hat
                                                 (duplicates merged)
muzero         index of 49 (1)       1           all 49 actions, prior softmax(logits)
============== ===================== =========== ======================================

Discrete actions are 7 throttle levels x 7 steer levels in [-1, 1] (paper, baselines);
index ``i`` is throttle ``levels[i // 7]``, steer ``levels[i % 7]``.

``expand`` receives the whole network output of the new node, so an adapter reads any head
(EfficientImitate: children from the policy and the behaviour-cloning heads). The adapters
are registered with their algorithms in :mod:`emts.training.algorithms`.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from emts.networks.distributions import safe_atanh, tanh_log_det
from emts.networks.muzero import MuZeroNet, NetOutput, NetworkConfig
from emts.training.primitives import TARGET_THROTTLES, PrimitiveLatents
from emts.search import (
    emts_root_prior,
    emts_root_sampling_log_density,
    emts_root_sampling_mixture,
    fused_expert_log_density,
    sampled_muzero_prior,
)

DISCRETE_LEVELS = np.linspace(-1.0, 1.0, 7)


class RootParams(NamedTuple):
    """Schedule values and options of the EMTS root at the current training step."""

    alpha: float = 0.0  # root sampling mixture weight of the experts
    gamma: float = 0.0  # prior boost weight of max_n pi_n
    prior_correction: str = "none"  # "none" (paper eq. 4) | "sampled_muzero"
    normalize_terms: bool = False
    expert_weights: tuple[float, ...] = ()  # m_n of p_ME (empty = uniform)
    density_space: str = "pre_squash"  # "pre_squash" (u = atanh z) | "latent" (the box) for P_adj, beta and p_ME
    primitive_children: int = 0  # the last M root children are straight speed-profile primitives (primitives.py)
    primitive_prior_share: float = 0.0  # > 0: the M primitives share this much root prior mass equally
    primitive_throttles: tuple[float, ...] = TARGET_THROTTLES  # target mean throttle of each primitive
    primitive_stop_speed: float = 0.0  # m/s: below it the braking primitives (throttle < 0) are invalid children


class RootChildren(NamedTuple):
    """The K root children of B roots, and what the policy target needs about them."""

    actions: np.ndarray  # [B, K, A] float32
    prior_logits: np.ndarray  # [B, K] float64 (log prior, any offset)
    valid: np.ndarray | None  # [B, K] bool (None = all valid)
    log_p_me: np.ndarray | None = None  # [B, K] float32: log p_ME(z_k | o) (EMTS)
    expert_latents: np.ndarray | None = None  # [B, N, d] float32 (EMTS)
    source: np.ndarray | None = None  # [B, K] int: -1 = network sample, n = expert n, -2 = primitive (EMTS)


class ActionAdapter:
    """Base class; see the module docstring. Subclasses set the class attributes."""

    name = "base"
    action_width = 1  # A
    decision_steps = 1  # env steps per decision (T); 1 = per-step actions
    uses_experts = False

    def network_config(self, base: NetworkConfig) -> NetworkConfig:
        return base

    def num_children(self, k: int) -> int:
        return k

    def root_children(self, net: MuZeroNet, out: NetOutput, obs: Tensor, speeds: Tensor, k: int, gen: torch.Generator,
                      rng: np.random.Generator, params: RootParams) -> RootChildren:
        """The K children of the B roots (obs [B, C, H, W] uint8, speeds [B] m/s)."""
        actions, logits, valid = self.expand(net, out, k, gen)
        return RootChildren(actions, logits, valid)

    def expand(self, net: MuZeroNet, out: NetOutput, k: int, gen: torch.Generator
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Children of B new nodes from their network output ``out`` (every head):
        ``(actions [B, K, A] float32, prior_logits [B, K], valid [B, K] | None)``."""
        raise NotImplementedError

    def net_action(self, action: Tensor) -> Tensor:
        """Tree action [B, A] float32 -> what ``recurrent_inference`` takes."""
        return action

    def env_actions(self, chosen: np.ndarray, speeds: np.ndarray) -> np.ndarray:
        """Chosen tree actions [B, A] -> env actions [B, T, 2] (skills) or [B, 2] (per step)."""
        raise NotImplementedError

    def children_log_prob(self, net: MuZeroNet, policy: Tensor, children: Tensor) -> Tensor:
        """Network log-probability [B, K] of stored children [B, K, A] (the policy loss)."""
        return net.policy_log_prob(policy, children)

    def entropy(self, net: MuZeroNet, policy: Tensor, samples: int, gen: torch.Generator | None = None) -> Tensor:
        return net.policy_distribution(policy).entropy(samples, gen)


def sample_mixture(policy: Tensor, num_components: int, dim: int, k: int, gen: torch.Generator | None,
                   squash: bool = True) -> Tensor:
    """k draws [B, k, D] from the (tanh) Gaussian mixture of flat policy params [B, M + 2MD].

    The same distribution as ``MuZeroNet.sample_children`` without the log-densities the inner
    nodes do not need (their prior is uniform): 7 tensor ops, ~3x cheaper at B = 1.
    """
    b, m, d = policy.shape[0], num_components, dim
    comp = torch.multinomial(torch.softmax(policy[:, :m], -1), k, replacement=True, generator=gen)  # [B, k]
    picked = policy[:, m:].view(b, 2, m, d).gather(2, comp.view(b, 1, k, 1).expand(b, 2, k, d))  # [B, 2, k, D]
    u = torch.addcmul(picked[:, 0], picked[:, 1].exp(), torch.randn(b, k, d, generator=gen, dtype=policy.dtype))
    return torch.tanh(u) if squash else u


class _ContinuousAdapter(ActionAdapter):
    def expand(self, net, out, k, gen):
        policy = out.policy
        spec = net.policy_spec
        actions = sample_mixture(policy, spec.num_components, spec.action_dim, k, gen, spec.squash)
        # beta = pi: Sampled MuZero's prior (beta_hat / beta) pi is 1/K per sample (uniform logits)
        return actions.numpy(), _zeros(policy.shape[0], k), None


class LatentSkillAdapter(_ContinuousAdapter):
    """EMTS: children are latent skills z in (-1, 1)^d, decoded to T actions with the current speed."""

    name = "emts"
    uses_experts = True

    def __init__(self, decoder, experts):
        self.decoder = decoder
        self.experts = experts
        self.action_width = int(decoder.latent_dim)
        # the brief's interface names it ``horizon``; emts.skills.vae's decoder calls it ``T``
        self.decision_steps = int(getattr(decoder, "horizon", None) or decoder.T)
        self._actions = getattr(decoder, "actions", None)  # (z [B, d], v0 [B]) -> actions [B, T, 2]
        if experts is not None and int(experts.latent_dim) != self.action_width:
            raise ValueError(f"experts give {experts.latent_dim}-d latents, the decoder takes {self.action_width}-d")

    def network_config(self, base: NetworkConfig) -> NetworkConfig:
        return dataclasses.replace(base, action_kind="continuous", action_dim=self.action_width, squash=True)

    def root_children(self, net, out, obs, speeds, k, gen, rng, params):
        """K samples from ``alpha mean_n pi_n + (1 - alpha) f``; prior from ``P_adj`` (see ``root_prior``).

        ``params.primitive_children = M``: the last M children are straight speed profiles at
        the current speed (hard brake, hold, brake, accelerate; :mod:`emts.training.primitives`),
        skills the experts and f in practice never propose.
        ``params.density_space="pre_squash"``: every density (f, pi_n, hence P_adj, beta and
        p_ME) is taken of ``u = atanh(z)``, i.e. the box density times ``prod_d (1 - z_d^2)``.
        Why: a tanh-squashed density on the box peaks at the box edges once its pre-squash
        spread exceeds 1/sqrt(2) (the shipped encoders' spreads are 0.4-1.0), so the box
        density favours extreme skills over the expert's intention; the pre-squash density
        peaks at it. Ratios such as ``P_adj / beta`` are the same in both spaces.
        """
        latents = self.experts.latents(obs, speeds)  # [B, N, d]
        net_z, _ = net.sample_children(out.policy, k, gen)  # [B, K, d]
        exp_z = self.experts.sample(latents, k, gen)  # [B, N, K, d]
        z, source = emts_root_sampling_mixture(net_z.numpy(), exp_z.numpy(), params.alpha, rng)
        z = np.ascontiguousarray(z, dtype=np.float32)
        valid = None
        if params.primitive_children:
            table = self.primitives(params.primitive_throttles)
            m = min(int(params.primitive_children), table.num_primitives, k)
            if m > 0:
                z[:, k - m:] = table.latents(speeds.numpy())[:, :m]
                source = source.copy()
                source[:, k - m:] = -2
                if params.primitive_stop_speed > 0.0:
                    # a stopped car's braking primitives are copies of "hold": keep one copy
                    braking = np.asarray(params.primitive_throttles[:m], dtype=np.float64) < 0.0  # [m]
                    stopped = speeds.numpy().astype(np.float64) < params.primitive_stop_speed  # [B]
                    valid = np.ones(z.shape[:2], dtype=bool)
                    valid[:, k - m:] = ~(stopped[:, None] & braking[None, :])
        zt = torch.from_numpy(z)
        log_f = net.policy_log_prob(out.policy, zt).double().numpy()  # [B, K]
        log_e = self.experts.log_density(zt, latents).double().numpy()  # [B, N, K]
        if params.density_space == "pre_squash":
            # log p_u(atanh z) = log p_z(z) + sum_d log(1 - z_d^2)
            log_jac = tanh_log_det(safe_atanh(zt.double())).numpy()  # [B, K]
            log_f = log_f + log_jac
            log_e = log_e + log_jac[:, None, :]
        logits = root_prior(log_f, log_e, params)
        if params.primitive_children and params.primitive_prior_share > 0.0:
            logits = reserve_prior_mass(logits, source == -2, params.primitive_prior_share)
        w = np.asarray(params.expert_weights, dtype=np.float64) if params.expert_weights else None
        log_p_me = fused_expert_log_density(log_e, w).astype(np.float32)
        return RootChildren(z, logits, valid, log_p_me, latents.numpy().astype(np.float32), source)

    def primitives(self, throttles: tuple[float, ...] = TARGET_THROTTLES):
        """The primitive-latent table of this decoder for these target throttles; built on first
        use per target set, 1-8 s on the shared machine; deterministic."""
        key = tuple(float(t) for t in throttles)
        cache = self.__dict__.setdefault("_primitive_tables", {})
        if key not in cache:
            cache[key] = PrimitiveLatents(self.env_actions, self.action_width, throttles=key)
        return cache[key]

    def env_actions(self, chosen, speeds):
        z = torch.from_numpy(np.ascontiguousarray(chosen, dtype=np.float32))
        v0 = torch.as_tensor(speeds, dtype=torch.float32)
        # acting needs the actions only: skip the decoder's state rollout when it offers that
        actions = self._actions(z, v0) if self._actions is not None else self.decoder.decode(z, v0)[0]
        return actions.numpy().astype(np.float64)


def reserve_prior_mass(logits: np.ndarray, reserved: np.ndarray, share: float) -> np.ndarray:
    """Prior logits [B, K] in which the ``reserved`` children [B, K] bool share ``share`` of the
    mass equally and the others keep their relative prior, scaled to ``1 - share``.

    Why: a primitive such as a hard brake sits where neither f nor any expert puts density, so
    under ``P_adj`` its prior is ~0 and pUCT never visits it, however well the model values it.
    """
    if not 0.0 <= share < 1.0:
        raise ValueError(f"the reserved prior share must lie in [0, 1), got {share}")
    logits = np.asarray(logits, dtype=np.float64)
    reserved = np.asarray(reserved, dtype=bool)
    m = reserved.sum(axis=1, keepdims=True)  # [B, 1]
    rest = np.where(reserved, -np.inf, logits)
    top = rest.max(axis=1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):  # rows with nothing (or everything) reserved are kept below
        log_norm = top + np.log(np.exp(rest - top).sum(axis=1, keepdims=True))
        out = np.where(reserved, np.log(share / np.maximum(m, 1)), np.log1p(-share) + logits - log_norm)
    keep = (m == 0) | (m == logits.shape[1])
    return np.where(keep, logits, out)


def root_prior(log_f: np.ndarray, log_experts: np.ndarray, params: RootParams) -> np.ndarray:
    """EMTS root prior logits [B, K] over K children drawn from the root sampling mixture beta.

    ``log P_adj = log(gamma max_n pi_n + (1 - gamma) f)`` (paper eq. 4). With
    ``prior_correction="sampled_muzero"`` the prior is Sampled MuZero's
    ``(beta_hat / beta) P_adj`` with ``beta = alpha mean_n pi_n + (1 - alpha) f`` (the density
    the children were drawn from) and ``beta_hat = 1/K`` per sample. Why: the K children are
    already concentrated where beta is high, so using ``P_adj`` directly would count that
    density twice (roughly ``beta * P_adj``); the correction makes the prior mass of a region
    approximate ``P_adj`` itself. Special cases: ``alpha = gamma = 0`` gives the uniform prior
    of Sampled MuZero; ``alpha = gamma`` with one expert gives uniform too (sampling already
    follows P_adj). ``prior_correction="none"`` passes ``log P_adj`` as is.
    """
    log_adj = emts_root_prior(log_f, log_experts, params.gamma, normalize_terms=params.normalize_terms)
    if params.prior_correction == "none":
        return log_adj
    log_beta = emts_root_sampling_log_density(log_f, log_experts, params.alpha)
    k = log_f.shape[1]
    logits, _ = sampled_muzero_prior(log_adj, log_beta, np.broadcast_to(np.arange(k), log_f.shape), duplicates="split")
    return logits


class ContinuousActionAdapter(_ContinuousAdapter):
    """Sampled MuZero, continuous: per-step ``[throttle, steer]`` from a tanh-squashed Gaussian."""

    name = "smz-continuous"
    action_width = 2

    def network_config(self, base: NetworkConfig) -> NetworkConfig:
        return dataclasses.replace(base, action_kind="continuous", action_dim=2, num_components=1, squash=True)

    def env_actions(self, chosen, speeds):
        return np.asarray(chosen, dtype=np.float64).reshape(-1, 2)


class _DiscreteAdapter(ActionAdapter):
    action_width = 1
    num_actions = 49

    def network_config(self, base: NetworkConfig) -> NetworkConfig:
        return dataclasses.replace(base, action_kind="discrete", num_actions=self.num_actions)

    def net_action(self, action: Tensor) -> Tensor:
        return action[:, 0].long()

    def env_actions(self, chosen, speeds):
        idx = np.asarray(chosen).reshape(-1).astype(np.int64)
        return np.stack([DISCRETE_LEVELS[idx // 7], DISCRETE_LEVELS[idx % 7]], axis=-1)

    def children_log_prob(self, net, policy, children):
        return torch.log_softmax(policy, dim=-1).gather(1, children[..., 0].long())


class FullExpansionAdapter(_DiscreteAdapter):
    """MuZero: every node has all 49 actions as children; prior = softmax of the policy logits."""

    name = "muzero"

    def num_children(self, k: int) -> int:
        return self.num_actions

    def expand(self, net, out, k, gen):
        b = out.policy.shape[0]
        actions = np.broadcast_to(np.arange(self.num_actions, dtype=np.float32)[None, :, None], (b, self.num_actions, 1))
        return actions, out.policy.double().numpy(), None


class SampledDiscreteAdapter(_DiscreteAdapter):
    """Sampled MuZero, discrete: K draws with replacement from pi; prior beta_hat = count / K,
    duplicates merged into their first copy (``sampled_muzero_prior``, beta = pi)."""

    name = "smz-discrete"

    def expand(self, net, out, k, gen):
        idx, logp = net.sample_children(out.policy, k, gen, replacement=True)
        lp = logp.double().numpy()
        logits, valid = sampled_muzero_prior(lp, lp, idx.numpy(), duplicates="merge")
        return idx.numpy().astype(np.float32)[..., None], logits, valid


_ZEROS: dict[tuple[int, int], np.ndarray] = {}


def _zeros(b: int, k: int) -> np.ndarray:
    z = _ZEROS.get((b, k))
    if z is None:
        z = _ZEROS[(b, k)] = np.zeros((b, k))  # shared: the search only reads prior logits
    return z
