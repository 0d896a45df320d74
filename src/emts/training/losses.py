"""The MuZero/EMTS training loss as small functions (paper eq. 6).

``l = sum_{j=0}^{J} l^r(u_{t+j}, r^j) + l^v(z_{t+j}, v^j) + l^p(pi_{t+j}, p^j) + c ||theta||^2``
(the L2 term is the optimiser's weight decay), plus an entropy bonus on the policy and,
optionally, extra terms (``LossTerm``: EfficientImitate's discriminator / behaviour cloning,
the EMTS expert-latent auxiliary loss).

The unroll follows MuZero: the hidden state's gradient is scaled by ``dynamics_grad_scale``
(0.5) at every recurrent step, and the losses of the J recurrent steps by ``1 / J``.
"""

from __future__ import annotations

from typing import Callable, NamedTuple, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

from emts.networks.muzero import MuZeroNet, NetOutput, scale_gradient
from emts.networks.support import support_cross_entropy
from emts.observation import Observation
from emts.training.adapters import ActionAdapter


class TorchBatch(NamedTuple):
    """UnrollBatch as tensors (same fields and shapes)."""

    obs: Observation  # at t: image [B, C, H, W] uint8 (+ the inputs the network reads)
    actions: Tensor  # [B, J, A]
    rewards: Tensor  # [B, J]
    reward_mask: Tensor  # [B, J]
    values: Tensor  # [B, J+1]
    value_mask: Tensor  # [B, J+1]
    children: Tensor  # [B, J+1, K, A]
    policy: Tensor  # [B, J+1, K]
    policy_mask: Tensor  # [B, J+1]
    expert_latents: Tensor | None  # [B, J+1, N, d]
    next_obs: Observation | None = None  # at t+1..t+J: image [B, J, C, H, W] (consistency loss only)
    next_obs_mask: Tensor | None = None  # [B, J]


class LossWeights(NamedTuple):
    value: float = 0.25
    reward: float = 1.0
    policy: float = 1.0
    entropy: float = 5e-3
    expert_aux: float = 0.0
    consistency: float = 0.0
    entropy_samples: int = 8
    dynamics_grad_scale: float = 0.5


class StepOutputs(NamedTuple):
    """Network outputs along the unroll: ``outs[0]`` from initial_inference, ``outs[j]`` after action j-1."""

    outs: list[NetOutput]


# A LossTerm maps (net, batch, unroll outputs) -> {name: scalar loss already weighted}.
LossTerm = Callable[[MuZeroNet, TorchBatch, StepOutputs], dict[str, Tensor]]


def masked_mean(x: Tensor, mask: Tensor) -> Tensor:
    """Mean of ``x`` [B] over the batch, counting masked entries as 0 (MuZero: divide by B)."""
    return (x * mask).sum() / mask.shape[0]


def scalar_loss(logits: Tensor, target: Tensor, mask: Tensor) -> Tensor:
    """Support cross-entropy of value / reward logits [B, L] against scalar targets [B]."""
    return masked_mean(support_cross_entropy(logits, target), mask)


def policy_loss(log_q: Tensor, target: Tensor, mask: Tensor) -> Tensor:
    """``-sum_k target_k log q(child_k)``: the network's log-density at the stored K children
    ([B, K]) against the policy target ([B, K]) -- Sampled MuZero's policy loss."""
    log_q = torch.where(target > 0, log_q, torch.zeros_like(log_q))  # 0 * (-inf) at invalid children
    return masked_mean(-(target * log_q).sum(-1), mask)


def expert_aux_loss(policy: Tensor, latents: Tensor, num_components: int, dim: int, mask: Tensor) -> Tensor:
    """MSE between ``tanh`` of mixture component m's mean and expert m's latent, m < min(M, N)."""
    b = policy.shape[0]
    means = torch.tanh(policy[:, num_components:num_components * (1 + dim)].view(b, num_components, dim))
    m = min(num_components, latents.shape[1])
    return masked_mean(((means[:, :m] - latents[:, :m]) ** 2).sum(-1).mean(-1), mask)


def consistency_loss(net: MuZeroNet, batch: TorchBatch, steps: StepOutputs) -> Tensor:
    """EfficientZero's temporal consistency, without its projection heads: the negative cosine
    similarity between the state the dynamics predicts after action j and the representation of
    the observation actually seen then (a constant target: no gradient into that representation),
    averaged over the J steps inside the trajectory. In [-1, 1]; -1 when they point the same way."""
    obs = batch.next_obs
    b, j = obs.image.shape[:2]
    flat = Observation(*(None if x is None else x.reshape(b * j, *x.shape[2:]) for x in obs))
    with torch.no_grad():
        target = net.represent(flat).view(b, j, -1)
    pred = torch.stack([out.state for out in steps.outs[1:j + 1]], 1)  # [B, J, S]
    cos = F.cosine_similarity(pred, target, dim=-1)  # [B, J]
    mask = batch.next_obs_mask
    return -(cos * mask).sum() / mask.sum().clamp(min=1.0)


def unroll(net: MuZeroNet, adapter: ActionAdapter, batch: TorchBatch, grad_scale: float) -> StepOutputs:
    """initial_inference at t, then J recurrent steps with the stored actions."""
    out = net.initial_inference(batch.obs)
    outs = [out]
    state = out.state
    for j in range(batch.actions.shape[1]):
        out = net.recurrent_inference(state, adapter.net_action(batch.actions[:, j]))
        outs.append(out)
        state = scale_gradient(out.state, grad_scale)
    return StepOutputs(outs)


def unroll_loss(net: MuZeroNet, adapter: ActionAdapter, batch: TorchBatch, w: LossWeights,
                extra_terms: Sequence[LossTerm] = (), gen: torch.Generator | None = None
                ) -> tuple[Tensor, dict[str, Tensor]]:
    """Total loss (scalar) and its named parts (detached scalars)."""
    steps = unroll(net, adapter, batch, w.dynamics_grad_scale)
    n_rec = batch.actions.shape[1]
    parts = {"value": 0.0, "reward": 0.0, "policy": 0.0, "entropy": 0.0}
    if batch.expert_latents is not None and w.expert_aux > 0:
        parts["expert_aux"] = 0.0
    spec = net.policy_spec
    # a discriminator reward head (EfficientImitate) is trained by its own LossTerm, not on rewards
    support_reward = net.config.reward_head == "support"
    for j, out in enumerate(steps.outs):
        scale = 1.0 if j == 0 else 1.0 / n_rec
        parts["value"] = parts["value"] + scale * scalar_loss(out.value_logits, batch.values[:, j], batch.value_mask[:, j])
        if j > 0 and support_reward:
            parts["reward"] = parts["reward"] + scale * scalar_loss(out.reward_logits, batch.rewards[:, j - 1],
                                                                    batch.reward_mask[:, j - 1])
        log_q = adapter.children_log_prob(net, out.policy, batch.children[:, j])
        parts["policy"] = parts["policy"] + scale * policy_loss(log_q, batch.policy[:, j], batch.policy_mask[:, j])
        ent = adapter.entropy(net, out.policy, w.entropy_samples, gen)
        parts["entropy"] = parts["entropy"] + scale * masked_mean(ent, batch.policy_mask[:, j])
        if "expert_aux" in parts:
            parts["expert_aux"] = parts["expert_aux"] + scale * expert_aux_loss(
                out.policy, batch.expert_latents[:, j], spec.num_components, spec.action_dim, batch.policy_mask[:, j])
    total = (w.value * parts["value"] + w.reward * parts["reward"] + w.policy * parts["policy"]
             - w.entropy * parts["entropy"])
    if "expert_aux" in parts:
        total = total + w.expert_aux * parts["expert_aux"]
    if batch.next_obs is not None and w.consistency > 0:
        parts["consistency"] = consistency_loss(net, batch, steps)
        total = total + w.consistency * parts["consistency"]
    for term in extra_terms:
        for name, val in term(net, batch, steps).items():
            parts[name] = val
            total = total + val
    return total, {k: (v.detach() if isinstance(v, Tensor) else torch.tensor(v)) for k, v in parts.items()}
