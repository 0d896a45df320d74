"""Skill VAE: motion encoder q_m(z | tau, v0) and skill decoder q_d(tau | z, v0).

* The **encoder** is an MLP over a T-step trajectory (actions ``[T, 2]``, states ``[T, 4]`` in
  the start frame, as features relative to driving straight on at ``v0``) and ``v0``; it
  gives the mean and log-variance of a diagonal Gaussian over an unbounded ``u``.
* The latent skill is ``z = tanh(u)`` in (-1, 1)^d, the box in which EMTS's search samples
  (a tanh-squashed Gaussian mixture). The prior is ``u ~ N(0, I)``; since tanh is a bijection
  the KL term computed in u-space equals the KL between the squashed distributions.
  ``encode`` returns ``tanh(mean)``.
* The **decoder** is an MLP from ``(z, v0)`` to the action sequence ``[T, 2]`` (tanh, so in
  [-1, 1]); the states follow from the calibrated bicycle model (:func:`rollout_torch`), so
  every z in the box decodes to a physically consistent trajectory.

Loss (per trajectory, averaged over the batch) = ``action_weight * MSE(actions)`` +
``position_weight * mean_t ||p_t - p_hat_t||`` [m] + ``speed_weight * mean_t |v_t - v_hat_t|``
[m/s] (off by default) + ``zeta * KL(q(u | tau) || N(0, I))``.

``SkillDecoder.decode(z [B, d], v0 [B]) -> (actions [B, T, 2], states [B, T, 4])`` is the API
the rest of emts uses; gradients flow through it (expert encoders train against a frozen
decoder), so wrap calls in ``torch.no_grad()`` when none are needed.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import torch
from torch import nn

from emts.errors import UserError
from emts.motion.bicycle import DEFAULT_PARAMS, BicycleParams, initial_state, rollout_torch
from emts.skills.config import SkillModelConfig

CHECKPOINT_KIND = "skill_vae"
DEFAULT_CHECKPOINT = Path(__file__).resolve().parent.parent / "assets" / "skills" / "skill_vae.safetensors"
V_SCALE = 10.0  # m/s, input scaling of speeds


def _mlp(n_in: int, n_out: int, hidden: int, layers: int) -> nn.Sequential:
    mods: list[nn.Module] = []
    d = n_in
    for _ in range(layers):
        mods += [nn.Linear(d, hidden), nn.SiLU()]
        d = hidden
    mods.append(nn.Linear(d, n_out))
    return nn.Sequential(*mods)


def trajectory_features(actions: torch.Tensor, states: torch.Tensor, v0: torch.Tensor, dt: float) -> torch.Tensor:
    """``[B, T*6 + 1]`` encoder input: actions, and states relative to driving straight on at v0
    (``x - v0 t`` [m], ``y`` [m], ``theta / 0.2`` rad, ``(v - v0) / 2`` m/s), plus ``v0 / 10``."""
    T = actions.shape[-2]
    t = torch.arange(1, T + 1, dtype=states.dtype, device=states.device) * dt
    v = v0[..., None]
    feats = torch.stack([states[..., 0] - v * t, states[..., 1], states[..., 2] / 0.2, (states[..., 3] - v) / 2.0], -1)
    return torch.cat([actions.flatten(-2), feats.flatten(-2), v / V_SCALE], -1)


class MotionEncoder(nn.Module):
    """q_m(u | tau, v0): ``forward(actions [B,T,2], states [B,T,4], v0 [B]) -> (mean, logvar)``."""

    def __init__(self, cfg: SkillModelConfig, dt: float = 0.1):
        super().__init__()
        self.cfg, self.dt = cfg, dt
        self.net = _mlp(cfg.T * 6 + 1, 2 * cfg.latent_dim, cfg.hidden, cfg.layers)

    def forward(self, actions, states, v0):
        h = self.net(trajectory_features(actions, states, v0, self.dt))
        mean, logvar = h.chunk(2, dim=-1)
        return mean, logvar.clamp(-12.0, 6.0)


class SkillDecoder(nn.Module):
    """q_d(tau | z, v0): actions from an MLP, states through the bicycle model."""

    def __init__(self, cfg: SkillModelConfig, params: BicycleParams = DEFAULT_PARAMS):
        super().__init__()
        self.cfg, self.params = cfg, params
        self.net = _mlp(cfg.latent_dim + 2, cfg.T * 2, cfg.hidden, cfg.layers)

    @property
    def latent_dim(self) -> int:
        return self.cfg.latent_dim

    @property
    def T(self) -> int:
        return self.cfg.T

    @property
    def horizon(self) -> int:
        """Alias of ``T`` (steps per skill)."""
        return self.cfg.T

    def actions(self, z: torch.Tensor, v0: torch.Tensor) -> torch.Tensor:
        """``[B, T, 2]`` actions ``[throttle, steer]`` in [-1, 1] for latents ``z [B, d]``, speeds ``v0 [B]``."""
        s = v0[..., None] / V_SCALE
        h = self.net(torch.cat([z, s, s * s], -1))
        return torch.tanh(h).unflatten(-1, (self.cfg.T, 2))

    def forward(self, z, v0):
        return self.decode(z, v0)

    def decode(self, z: torch.Tensor, v0: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Decode skills: ``z [B, d]`` in [-1, 1]^d and initial speeds ``v0 [B]`` m/s ->
        ``(actions [B, T, 2], states [B, T, 4])``, states ``[x, y, theta, v]`` after each action
        in the start frame (origin, heading 0). Values outside the box are clipped."""
        if z.shape[-1] != self.cfg.latent_dim:
            raise ValueError(f"z has {z.shape[-1]} dims, this decoder takes {self.cfg.latent_dim}")
        z = z.clamp(-1.0, 1.0)
        v0 = v0.to(z.dtype).expand(z.shape[:-1])
        actions = self.actions(z, v0)
        states = rollout_torch(initial_state(v0), actions, self.params)
        return actions, states


def kl_standard_normal(mean: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """KL(N(mean, exp(logvar)) || N(0, I)) summed over the last dim."""
    return 0.5 * (mean.pow(2) + logvar.exp() - 1.0 - logvar).sum(-1)


class SkillVAE(nn.Module):
    def __init__(self, cfg: SkillModelConfig = SkillModelConfig(), params: BicycleParams = DEFAULT_PARAMS):
        super().__init__()
        self.cfg, self.params = cfg, params
        self.encoder = MotionEncoder(cfg, params.dt)
        self.decoder = SkillDecoder(cfg, params)

    def encode(self, actions, states, v0, sample: bool = False, generator: torch.Generator | None = None):
        """``z [B, d]`` in (-1, 1): ``tanh`` of the posterior mean (or of a sample)."""
        mean, logvar = self.encoder(actions, states, v0)
        if sample:
            eps = torch.randn(mean.shape, generator=generator, dtype=mean.dtype, device=mean.device)
            mean = mean + eps * (0.5 * logvar).exp()
        return torch.tanh(mean)

    def loss(self, actions, states, v0, zeta: float, action_weight: float = 1.0, position_weight: float = 1.0,
             speed_weight: float = 0.0, generator: torch.Generator | None = None) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        mean, logvar = self.encoder(actions, states, v0)
        eps = torch.randn(mean.shape, generator=generator, dtype=mean.dtype, device=mean.device)
        z = torch.tanh(mean + eps * (0.5 * logvar).exp())
        a_hat, s_hat = self.decoder.decode(z, v0)
        act = (a_hat - actions).pow(2).mean((-1, -2))
        pos = (s_hat[..., :2] - states[..., :2]).pow(2).sum(-1).add(1e-9).sqrt().mean(-1)
        speed = (s_hat[..., 3] - states[..., 3]).abs().mean(-1)
        kl = kl_standard_normal(mean, logvar)
        total = (action_weight * act + position_weight * pos + speed_weight * speed + zeta * kl).mean()
        return total, {"loss": total.detach(), "action_mse": act.mean().detach(), "ade_m": pos.mean().detach(),
                       "speed_mae": speed.mean().detach(), "kl": kl.mean().detach(), "ade_per_sample": pos.detach()}


# --------------------------------------------------------------------------------------------
# Checkpoints
def save_skill_model(model: SkillVAE, path: str | Path, extra: dict[str, Any] | None = None) -> None:
    from emts.utils.io import save_checkpoint

    meta = {"kind": CHECKPOINT_KIND, "model": dataclasses.asdict(model.cfg), "bicycle": model.params.to_dict(),
            **(extra or {})}
    save_checkpoint(path, model.state_dict(), meta)


def load_skill_model(path: str | Path = DEFAULT_CHECKPOINT) -> SkillVAE:
    """The VAE stored at ``path``, in eval mode; a missing, corrupt or mismatched file raises
    :class:`~emts.errors.UserError` saying what is wrong."""
    from emts.config import from_dict
    from emts.utils.io import load_checkpoint

    tensors, meta = load_checkpoint(path, kind=CHECKPOINT_KIND)
    try:
        cfg = from_dict(SkillModelConfig, meta["model"])
        params = BicycleParams.from_dict(meta["bicycle"])
    except KeyError as exc:
        raise UserError(f"checkpoint {path} lacks the {exc.args[0]!r} metadata of a skill VAE; re-create it") from None
    model = SkillVAE(cfg, params)
    expected = model.state_dict()
    missing = sorted(set(expected) - set(tensors))
    unexpected = sorted(set(tensors) - set(expected))
    if missing or unexpected:
        raise UserError(f"checkpoint {path} does not match the skill VAE architecture "
                        f"(missing {missing[:3]}, unexpected {unexpected[:3]}); re-train it with this version of emts")
    for k, v in expected.items():
        if tuple(tensors[k].shape) != tuple(v.shape):
            raise UserError(f"checkpoint {path}: tensor {k} has shape {tuple(tensors[k].shape)} but the config "
                            f"(latent_dim={cfg.latent_dim}, T={cfg.T}, hidden={cfg.hidden}) needs {tuple(v.shape)}; re-create it")
        if not torch.isfinite(tensors[k]).all():
            raise UserError(f"checkpoint {path}: tensor {k} holds NaN/inf values; re-train it")
    model.load_state_dict({k: tensors[k].to(v.dtype) for k, v in expected.items()})
    model.eval()
    model.metadata = meta
    return model


_DEFAULT_MODEL: SkillVAE | None = None


def load_default_model() -> SkillVAE:
    """The shipped VAE (``emts/assets/skills/skill_vae.safetensors``), cached, eval mode."""
    global _DEFAULT_MODEL
    if _DEFAULT_MODEL is None:
        if not DEFAULT_CHECKPOINT.is_file():
            raise UserError(f"the shipped skill model is missing ({DEFAULT_CHECKPOINT}); reinstall emts or train one "
                            "with `emts skills train` and pass its path")
        _DEFAULT_MODEL = load_skill_model(DEFAULT_CHECKPOINT)
    return _DEFAULT_MODEL


def load_default_decoder() -> SkillDecoder:
    """The shipped skill decoder in eval mode, parameters frozen (``requires_grad=False``)."""
    dec = load_default_model().decoder
    for p in dec.parameters():
        p.requires_grad_(False)
    return dec


def latent_grid(d: int, n_per_dim: int) -> torch.Tensor:
    """``[n^d, d]`` regular grid over [-1, 1]^d."""
    axes = [torch.linspace(-1.0, 1.0, n_per_dim)] * d
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, d)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())

