"""The learner: one optimiser step per ``update(batch)``; stops on a non-finite loss."""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from emts.errors import UserError
from emts.networks.muzero import MuZeroNet
from emts.observation import to_torch as to_torch_observation
from emts.training.adapters import ActionAdapter
from emts.training.config import LearnerConfig
from emts.training.losses import LossTerm, LossWeights, TorchBatch, unroll_loss
from emts.training.targets import UnrollBatch


class TrainingDiverged(UserError):
    """The loss became NaN or infinite (the CLI prints the one-line message)."""

    exit_code = 4


def to_torch(batch: UnrollBatch) -> TorchBatch:
    def t(x):
        return None if x is None else torch.from_numpy(np.ascontiguousarray(x))

    return TorchBatch(to_torch_observation(batch.obs), t(batch.actions), t(batch.rewards), t(batch.reward_mask),
                      t(batch.values), t(batch.value_mask), t(batch.children), t(batch.policy), t(batch.policy_mask),
                      t(batch.expert_latents),
                      None if batch.next_obs is None else to_torch_observation(batch.next_obs), t(batch.next_obs_mask))


def loss_weights(cfg: LearnerConfig, expert_aux: float = 0.0) -> LossWeights:
    return LossWeights(value=cfg.value_weight, reward=cfg.reward_weight, policy=cfg.policy_weight,
                       entropy=cfg.entropy_weight, expert_aux=expert_aux, consistency=cfg.consistency_weight,
                       entropy_samples=cfg.entropy_samples,
                       dynamics_grad_scale=cfg.dynamics_grad_scale)


class Learner:
    """Adam on the unroll loss. ``extra_terms`` are added to the loss (EfficientImitate hooks)."""

    def __init__(self, net: MuZeroNet, adapter: ActionAdapter, cfg: LearnerConfig, expert_aux: float = 0.0,
                 extra_terms: Sequence[LossTerm] = (), seed: int = 0):
        self.net = net
        self.adapter = adapter
        self.cfg = cfg
        self.weights = loss_weights(cfg, expert_aux)
        self.extra_terms = list(extra_terms)
        self.optimizer = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.gen = torch.Generator().manual_seed(int(seed) + 7919)
        self.steps = 0

    def update(self, batch: UnrollBatch) -> dict[str, float]:
        """One optimiser step; returns the loss parts as floats. Raises TrainingDiverged on NaN."""
        self.net.train()
        tb = to_torch(batch)
        total, parts = unroll_loss(self.net, self.adapter, tb, self.weights, self.extra_terms, self.gen)
        if not torch.isfinite(total):
            bad = [k for k, v in parts.items() if not torch.isfinite(v)]
            raise TrainingDiverged(f"the training loss became {float(total.detach())} at learner step {self.steps + 1} "
                                   f"(non-finite parts: {', '.join(bad) or 'total'}); the run stopped and its last good "
                                   "checkpoint is kept: lower --learner.lr or --learner.grad_clip and resume")
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(self.net.parameters(),
                                                   self.cfg.grad_clip if self.cfg.grad_clip > 0 else float("inf"))
        if not torch.isfinite(grad_norm):
            raise TrainingDiverged(f"the gradient became non-finite at learner step {self.steps + 1}; the run stopped "
                                   "and its last good checkpoint is kept: lower --learner.lr and resume")
        self.optimizer.step()
        self.steps += 1
        out = {k: float(v) for k, v in parts.items()}
        out["total"] = float(total.detach())
        out["grad_norm"] = float(grad_norm)
        return out

    def parameters_finite(self) -> bool:
        return all(bool(torch.isfinite(p).all()) for p in self.net.parameters())
