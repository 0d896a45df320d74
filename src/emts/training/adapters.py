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
from emts.observation import Observation
from emts.search import emts_root, fused_expert_log_density, sampled_muzero_prior
from emts.search.emts_root import RootParams, reserve_prior_mass, root_prior  # noqa: F401 (the adapters' API)
from emts.training.primitives import TARGET_THROTTLES, PrimitiveLatents

DISCRETE_LEVELS = np.linspace(-1.0, 1.0, 7)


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

    def root_children(self, net: MuZeroNet, out: NetOutput, obs: Observation, k: int, gen: torch.Generator,
                      rng: np.random.Generator, params: RootParams) -> RootChildren:
        """The K children of the B roots (``obs``: their observations as tensors)."""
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

    def root_children(self, net, out, obs, k, gen, rng, params):
        """K samples from ``alpha mean_n pi_n + (1 - alpha) f``, optionally the N experts' latents
        in the first slots and M primitives in the last, prior ``P_adj`` (:mod:`emts.search.emts_root`,
        which holds the arithmetic; here the network and the experts draw the samples and give the
        densities)."""
        speeds = obs.speed  # [B] m/s
        latents = self.experts.latents(obs.image, speeds)  # [B, N, d]
        net_z, _ = net.sample_children(out.policy, k, gen)  # [B, K, d]
        exp_z = self.experts.sample(latents, k, gen)  # [B, N, K, d]
        prims = self.primitives(params.primitive_throttles).latents(speeds.numpy()) if params.primitive_children else None
        z, source, valid = emts_root.root_children(net_z.numpy(), exp_z.numpy(), params, rng, prims, speeds.numpy(),
                                                  latents.numpy())
        zt = torch.from_numpy(z)
        log_f = net.policy_log_prob(out.policy, zt).double().numpy()  # [B, K]
        log_e = self.experts.log_density(zt, latents).double().numpy()  # [B, N, K]
        pre_squash = params.density_space == "pre_squash"
        log_jac = tanh_log_det(safe_atanh(zt.double())).numpy() if pre_squash else None
        log_peaks = None
        if params.equal_peaks:  # each expert's density at its own latent: [B, N]
            mu = latents.clamp(-emts_root.LATENT_CLIP, emts_root.LATENT_CLIP)
            log_peaks = torch.diagonal(self.experts.log_density(mu, latents), dim1=1, dim2=2).double().numpy()
            if pre_squash:
                log_peaks = log_peaks + tanh_log_det(safe_atanh(mu.double())).numpy()
        logits, log_e = emts_root.root_prior_logits(log_f, log_e, source, params, log_jac, log_peaks)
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
