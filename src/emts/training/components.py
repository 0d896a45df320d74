"""Skill decoder and expert ensemble for training: the shipped ones, or stand-ins.

The real components are built elsewhere (``emts.skills.vae.load_default_decoder`` and
``emts.experts.encoder.ExpertEnsemble``); until they are installed, ``load_decoder`` /
``load_experts`` return stand-ins with the same interface:

* decoder: ``decode(z [B, d] in [-1, 1]^d, v0 [B] m/s) -> (actions [B, T, 2], states [B, T, 4])``,
  ``latent_dim``, ``horizon``;
* experts: ``num_experts`` N, ``latent_dim`` d, ``latents(obs uint8 [B, C, H, W], speed [B] m/s) -> [B, N, d]``
  in (-1, 1), ``log_density(z [B, K, d], latents [B, N, d]) -> [B, N, K]`` (normalised densities on
  the box), ``sample(latents [B, N, d], n, generator) -> [B, N, n, d]``.

The stand-in decoder reads z as ``(throttle, steer at t=0, steer at t=T-1)`` with the steer
ramped linearly; the stand-in experts are truncated Gaussians on the box around fixed
"keep the lane at three speeds" latents (obs-independent), so the search and training
plumbing runs on MetaDrive before the real encoders exist. The toy task has its own
obs-dependent experts (:mod:`emts.training.toy`, chosen by its scenario record).
"""

from __future__ import annotations

import math
import sys
from typing import Protocol

import torch
from torch import Tensor

from emts.errors import UserError

_SQRT2 = math.sqrt(2.0)
_BOX_EDGE = 1.0 - 1e-6


class SkillDecoder(Protocol):
    latent_dim: int
    horizon: int

    def decode(self, z: Tensor, v0: Tensor) -> tuple[Tensor, Tensor]: ...


class ExpertEnsembleLike(Protocol):
    num_experts: int
    latent_dim: int

    def latents(self, obs: Tensor, speed: Tensor | None = None) -> Tensor: ...

    def log_density(self, z: Tensor, latents: Tensor) -> Tensor: ...

    def sample(self, latents: Tensor, n: int, generator: torch.Generator | None = None) -> Tensor: ...


# -- decoder stand-in ------------------------------------------------------------------------


class RampControlDecoder:
    """Stand-in skill decoder: z = (throttle, steer_0, steer_T) -> T constant-throttle, ramped-steer actions.

    The steer action is ``steer_scale * z_steer`` (MetaDrive's full steer lock is far too much
    at speed: the MetaDrive stand-in uses 0.15; the toy task 1.0). ``states`` integrate a
    kinematic bicycle (wheelbase 2.5 m, 3 m/s^2 per unit throttle, ``max_steer_rad`` per unit
    steer action, speed in [0, 10] m/s, dt 0.1 s) from the origin at speed ``v0``.
    """

    latent_dim = 3
    name = "stand-in"

    def __init__(self, horizon: int = 10, dt: float = 0.1, wheelbase: float = 2.5, accel: float = 3.0,
                 max_steer_rad: float = 0.5, max_speed: float = 10.0, steer_scale: float = 1.0):
        self.horizon = horizon
        self.steer_scale = steer_scale
        self.dt, self.wheelbase, self.accel = dt, wheelbase, accel
        self.max_steer_rad, self.max_speed = max_steer_rad, max_speed
        self._ramp = torch.linspace(0.0, 1.0, horizon)  # [T]

    def actions(self, z: Tensor, v0: Tensor | None = None) -> Tensor:
        """``[B, T, 2]`` actions of latents ``z [B, 3]`` (the speed does not change them)."""
        z = torch.as_tensor(z, dtype=torch.float32).clamp(-1.0, 1.0)
        b = z.shape[0]
        throttle = z[:, :1].expand(b, self.horizon)
        steer = self.steer_scale * (z[:, 1:2] + (z[:, 2:3] - z[:, 1:2]) * self._ramp)  # [B, T]
        return torch.stack([throttle, steer], dim=-1)

    def decode(self, z: Tensor, v0: Tensor) -> tuple[Tensor, Tensor]:
        actions = self.actions(z)  # [B, T, 2]
        v = torch.as_tensor(v0, dtype=torch.float32).reshape(-1).clone()
        b = actions.shape[0]
        x = torch.zeros(b)
        y = torch.zeros(b)
        th = torch.zeros(b)
        states = []
        for t in range(self.horizon):
            v = (v + actions[:, t, 0] * self.accel * self.dt).clamp(0.0, self.max_speed)
            th = th + v / self.wheelbase * torch.tan(actions[:, t, 1] * self.max_steer_rad) * self.dt
            x = x + v * torch.cos(th) * self.dt
            y = y + v * torch.sin(th) * self.dt
            states.append(torch.stack([x, y, th, v], dim=-1))
        return actions, torch.stack(states, dim=1)


# -- experts: truncated Gaussians on the box ---------------------------------------------------


def _ndtr(x: Tensor) -> Tensor:
    return 0.5 * torch.erfc(-x / _SQRT2)


class BoxGaussianExperts:
    """Experts whose intention density is a diagonal Gaussian truncated to ``(-1, 1)^d``.

    ``std [N]`` per expert. Subclasses implement ``latents(obs) -> [B, N, d]``.
    """

    def __init__(self, std: list[float] | tuple[float, ...], latent_dim: int = 3):
        self.std = torch.tensor(std, dtype=torch.float32)  # [N]
        self.num_experts = len(std)
        self.latent_dim = latent_dim

    def latents(self, obs: Tensor, speed: Tensor | None = None) -> Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def _bounds(self, mu: Tensor, sigma: Tensor) -> tuple[Tensor, Tensor]:
        return _ndtr((-1.0 - mu) / sigma), _ndtr((1.0 - mu) / sigma)

    def log_density(self, z: Tensor, latents: Tensor) -> Tensor:
        """z [B, K, d], latents [B, N, d] -> log density [B, N, K] of each expert at each z."""
        mu = latents.clamp(-_BOX_EDGE, _BOX_EDGE).unsqueeze(2)  # [B, N, 1, d]
        sigma = self.std.view(1, -1, 1, 1)
        zz = z.unsqueeze(1)  # [B, 1, K, d]
        lo, hi = self._bounds(mu, sigma)
        mass = (hi - lo).clamp_min(1e-12).log()  # [B, N, 1, d]
        logpdf = -0.5 * ((zz - mu) / sigma) ** 2 - torch.log(sigma) - 0.5 * math.log(2 * math.pi) - mass
        inside = (zz.abs() <= 1.0).all(-1)
        return torch.where(inside, logpdf.sum(-1), torch.full_like(logpdf[..., 0], -math.inf))

    def sample(self, latents: Tensor, n: int, generator: torch.Generator | None = None) -> Tensor:
        """latents [B, N, d] -> samples [B, N, n, d] by inverse-CDF sampling of the truncated Gaussian."""
        b, m, d = latents.shape
        mu = latents.clamp(-_BOX_EDGE, _BOX_EDGE).unsqueeze(2)
        sigma = self.std.view(1, -1, 1, 1)
        lo, hi = self._bounds(mu, sigma)
        u = torch.rand(b, m, n, d, generator=generator)
        p = (lo + u * (hi - lo)).clamp(1e-7, 1.0 - 1e-7)
        return (mu + sigma * torch.special.ndtri(p)).clamp(-_BOX_EDGE, _BOX_EDGE)


class ConstantExperts(BoxGaussianExperts):
    """Stand-in MetaDrive experts: "keep the lane" at three throttle levels (obs-independent).

    Their latents are chosen *for the decoder in use*: on a grid of z the decoder's actions
    (at 8 m/s) are compared with "steer 0, throttle 0.3 / 0.6 / 0.9" and the closest z is
    taken, so the stand-in means the same thing whichever decoder is installed.
    """

    name = "stand-in"
    THROTTLES = (0.3, 0.6, 0.9)

    def __init__(self, decoder: SkillDecoder | None = None):
        d = int(decoder.latent_dim) if decoder is not None else 3
        super().__init__(std=(0.3, 0.3, 0.3), latent_dim=d)
        self._latents = self._keep_lane_latents(decoder) if decoder is not None else \
            torch.tensor([[t, 0.0, 0.0] for t in self.THROTTLES])

    def _keep_lane_latents(self, decoder: SkillDecoder) -> torch.Tensor:
        d = int(decoder.latent_dim)
        axes = [torch.linspace(-0.9, 0.9, 13 if d <= 3 else 5)] * d
        grid = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, d)
        with torch.no_grad():
            actions, _ = decoder.decode(grid, torch.full((grid.shape[0],), 8.0))
        thr, steer = actions[..., 0].mean(-1), actions[..., 1].abs().mean(-1)
        out = [grid[torch.argmin((thr - t).abs() + 3.0 * steer)] for t in self.THROTTLES]
        return torch.stack(out).clamp(-0.999, 0.999)

    def latents(self, obs: Tensor, speed: Tensor | None = None) -> Tensor:
        return self._latents.unsqueeze(0).expand(obs.shape[0], -1, -1).clone()


# -- loaders -----------------------------------------------------------------------------------


def _warn(msg: str) -> None:
    sys.stderr.write(f"emts: note: {msg}\n")


METADRIVE_STEER_SCALE = 0.15


def load_decoder(choice: str = "auto") -> SkillDecoder:
    """``auto``: the shipped decoder if installed (else the stand-in, with a note); ``default``; ``stand-in``."""
    if choice == "stand-in":
        return RampControlDecoder(steer_scale=METADRIVE_STEER_SCALE)
    try:
        from emts.skills.vae import load_default_decoder  # built by the skills work
    except ImportError:
        if choice == "default":
            raise UserError("the shipped skill decoder (emts.skills.vae) is not installed in this build; "
                            "use --skills.decoder stand-in") from None
        _warn("skill decoder: emts.skills.vae is not installed, using the stand-in ramp decoder")
        return RampControlDecoder(steer_scale=METADRIVE_STEER_SCALE)
    try:
        return load_default_decoder()
    except (UserError, FileNotFoundError) as exc:
        if choice == "default":
            raise
        _warn(f"skill decoder: {exc}; using the stand-in ramp decoder")
        return RampControlDecoder(steer_scale=METADRIVE_STEER_SCALE)


def resolve_package_path(path):
    """``path`` as given if it exists; else a repository path ``src/emts/REST`` as the installed
    package's ``REST`` (the shipped assets travel with the package), so configs that name the
    shipped encoders work outside a checkout too."""
    from pathlib import Path

    p = Path(path)
    parts = p.parts
    if not p.exists() and len(parts) > 2 and parts[:2] == ("src", "emts"):
        packaged = Path(__file__).resolve().parents[1].joinpath(*parts[2:])
        if packaged.exists():
            return packaged
    return p


def load_experts(choice: str = "auto", decoder: SkillDecoder | None = None,
                 paths: tuple[str, ...] = ()) -> ExpertEnsembleLike:
    """``auto``: the shipped ExpertEnsemble if installed (else the stand-in); ``default``; ``stand-in``.

    ``paths``: encoder checkpoints to use instead of the shipped ones (``auto`` / ``default``).
    The stand-in's latents are fitted to ``decoder`` (see :class:`ConstantExperts`). The toy
    task's experts come with its scenario record (:mod:`emts.training.scenarios`)."""
    if choice == "stand-in":
        return ConstantExperts(decoder)
    try:
        from emts.experts.encoder import ExpertEnsemble  # built by the experts work
    except ImportError:
        if choice == "default":
            raise UserError("the shipped expert encoders (emts.experts.encoder) are not installed in this build; "
                            "use --experts.source stand-in") from None
        _warn("experts: emts.experts.encoder is not installed, using the stand-in constant experts")
        return ConstantExperts(decoder)
    if paths:
        paths = [resolve_package_path(p) for p in paths]
        missing = [str(p) for p in paths if not p.is_file()]
        if missing:
            raise UserError(f"config key 'experts.encoders': no encoder checkpoint at {', '.join(missing)}; "
                            "train one with `emts experts train`")
        return ExpertEnsemble.load([str(p) for p in paths])
    try:
        return ExpertEnsemble.load_default()
    except (UserError, FileNotFoundError) as exc:
        if choice == "default":
            raise
        _warn(f"experts: {exc}; using the stand-in constant experts")
        return ConstantExperts(decoder)


def component_name(obj) -> str:
    return getattr(obj, "name", type(obj).__module__ + "." + type(obj).__name__)


__all__ = ["SkillDecoder", "ExpertEnsembleLike", "RampControlDecoder", "BoxGaussianExperts", "ConstantExperts",
           "load_decoder", "load_experts", "component_name"]
