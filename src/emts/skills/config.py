"""Configuration of the skill VAE and its training (torch-free, so the CLI starts fast)."""

from __future__ import annotations

from dataclasses import dataclass

from emts.config import param, section


@dataclass(frozen=True)
class SkillModelConfig:
    latent_dim: int = param(3, "dimension d of the skill latent z in [-1, 1]^d (authors: 3)", low=1, high=64)
    T: int = param(10, "steps per skill (0.1 s each)", low=2, high=50)
    hidden: int = param(256, "width of the encoder and decoder MLPs", low=8, high=4096)
    layers: int = param(3, "hidden layers of each MLP", low=1, high=8)


@dataclass(frozen=True)
class SkillTrainConfig:
    model: SkillModelConfig = section(SkillModelConfig, "network sizes")
    epochs: int = param(300, "passes over the training split", low=1, high=100000)
    batch_size: int = param(512, "trajectories per step", low=1, high=65536)
    lr: float = param(2e-3, "AdamW learning rate (cosine decay to 5 %)", low=1e-6, high=1.0)
    weight_decay: float = param(1e-5, "AdamW weight decay", low=0.0, high=1.0)
    zeta: float = param(1e-3, "KL weight zeta of the ELBO", low=0.0, high=100.0)
    kl_warmup_epochs: int = param(20, "epochs over which zeta ramps up linearly from 0", low=0, high=100000)
    action_weight: float = param(1.0, "weight of the action MSE", low=0.0, high=1000.0)
    position_weight: float = param(1.0, "weight of the mean position error [m]", low=0.0, high=1000.0)
    speed_weight: float = param(0.0, "weight of the mean speed error [m/s]", low=0.0, high=1000.0)
    balance: float = param(0.5, "family balancing: sample weight count(family)^-balance (0 none, 1 equal families)", low=0.0, high=1.0)
    family_reweight: float = param(1.0, "minimax family weighting: sample families by (family ADE / mean ADE)^this, "
                                   "smoothed per epoch (0 off)", low=0.0, high=4.0)
    test_share: float = param(0.1, "held-out share of the library", low=0.0, high=0.9)
    split_seed: int = param(0, "seed of the train/test split", low=0)
    seed: int = param(0, "seed of initialisation and sampling", low=0)
    eval_every: int = param(10, "epochs between held-out evaluations", low=1, high=100000)
    threads: int = param(1, "torch CPU threads", low=1, high=256)

    def validate(self) -> None:
        from emts.errors import UserError

        if self.kl_warmup_epochs > self.epochs:
            raise UserError(f"config key 'kl_warmup_epochs': {self.kl_warmup_epochs} exceeds epochs={self.epochs}")
