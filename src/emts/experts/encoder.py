"""Expert intention encoders ``pi_theta_n(o) -> z`` and their densities ``pi_n(z | o)``.

**Network** (one per expert, shared architecture). A small CNN over the bird's-eye view at the
window start (``uint8 [5, 84, 84]``, scaled to [0, 1]) -- conv 8x8/4 (16) -> conv 4x4/2 (32) ->
conv 3x3/2 (32), SiLU -- flattened (512) and concatenated with the current speed
(``v / 10``, ``(v / 10)^2``), then an MLP (``hidden``) to the latent ``z = tanh(.)`` in
(-1, 1)^d. :class:`EncoderBank` holds N such networks as *one* module: the convolutions are
grouped (``groups=N``) and the MLPs batched matrix products, so all experts run in a single
forward pass (what the EMTS search calls once per planning decision).

**Training** (paper III-B): with the skill decoder frozen, minimise
``|| decode(pi_theta_n(o_t), v_t).actions - [a_t .. a_{t+T-1}] ||^2`` over windows of the
expert's demonstrations (train/validation split by episode).

**Density.** ``pi_n(z | o)`` is a tanh-squashed diagonal Gaussian on the open box:
``u = atanh(z) ~ N(atanh(mu_n(o)), diag(sigma_n^2))``, so

    log pi_n(z | o) = sum_d [ log N(atanh z_d; atanh mu_d, sigma_d^2) - log(1 - z_d^2) ],

exactly normalised on (-1, 1)^d (change of variables through the bijection tanh). The spread
``sigma_n`` (one per latent dimension and expert) is *fitted*, not learned: after training it is
the root-mean-square, over validation windows, of ``atanh(z*) - atanh(mu_n(o))``, where ``z*``
is the best latent for the window's true actions (found by gradient descent through the frozen
decoder), clipped to [``SIGMA_MIN``, ``SIGMA_MAX``]. It measures how far the encoder's intention
is from the expert's actual next T actions in the latent space the search samples in.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from torch import nn

from emts.errors import UserError

CHECKPOINT_KIND = "expert_encoder"
ASSET_DIR = Path(__file__).resolve().parent.parent / "assets" / "experts"
DEFAULT_EXPERTS = ("expert-normal", "expert-aggressive", "expert-cruise")
V_SCALE = 10.0
SIGMA_MIN, SIGMA_MAX = 0.05, 2.0
_EPS = 1e-6

CONV = ((16, 8, 4), (32, 4, 2), (32, 3, 2))  # (channels, kernel, stride); 84 -> 20 -> 9 -> 4


def default_checkpoint(name: str) -> Path:
    return ASSET_DIR / f"{name}.safetensors"


#: Shipped encoder sets per scenario protocol (docs/experts.md, "What is shipped"): the strict
#: protocol's DAgger-trained set (what the EMTS recipe used before protocols existed) and the paper
#: protocol's set, trained on paper-protocol demonstrations. A folder ``<set>/<scenario>/`` holding
#: all three encoders takes precedence over the set's pooled encoders for that scenario.
SHIPPED_SETS = {"strict": ASSET_DIR / "dagger", "paper": ASSET_DIR / "paper"}


def shipped_encoder_paths(protocol: str, scenario: str) -> tuple[Path, ...]:
    """The shipped encoders (one per expert of :data:`DEFAULT_EXPERTS`) for a scenario protocol."""
    if protocol not in SHIPPED_SETS:
        raise UserError(f"no shipped expert encoders for protocol {protocol!r}; choose one of {', '.join(SHIPPED_SETS)}")
    root = SHIPPED_SETS[protocol]
    for folder in (root / scenario, root):
        paths = tuple(folder / f"{name}.safetensors" for name in DEFAULT_EXPERTS)
        if all(p.is_file() for p in paths):
            return paths
    raise UserError(f"shipped {protocol} expert encoders missing under {root}; train them with `emts experts train` "
                    "(docs/experts.md)")


class EncoderBank(nn.Module):
    """N intention encoders evaluated together: ``forward(obs [B,5,84,84], speed [B]) -> z [B, N, d]``."""

    def __init__(self, num_experts: int = 1, latent_dim: int = 3, hidden: int = 128, dropout: float = 0.0):
        super().__init__()
        self.num_experts, self.latent_dim, self.hidden = num_experts, latent_dim, hidden
        self.dropout = nn.Dropout(dropout)  # training only (no parameters; inference is unaffected)
        n = num_experts
        layers: list[nn.Module] = []
        c_in = 5
        for c, k, s in CONV:
            layers += [nn.Conv2d(c_in * n, c * n, k, s, groups=n), nn.SiLU()]
            c_in = c
        self.conv = nn.Sequential(*layers)
        self.feat = CONV[-1][0] * 4 * 4
        self.w1 = nn.Parameter(torch.empty(n, self.feat + 2, hidden))
        self.b1 = nn.Parameter(torch.zeros(n, hidden))
        self.w2 = nn.Parameter(torch.empty(n, hidden, latent_dim))
        self.b2 = nn.Parameter(torch.zeros(n, latent_dim))
        for w in (self.w1, self.w2):
            for i in range(n):
                nn.init.kaiming_uniform_(w.data[i].T, a=math.sqrt(5))  # as nn.Linear
        with torch.no_grad():
            self.w2.mul_(0.1)  # start near z = 0 (the middle of the box)

    def forward(self, obs: torch.Tensor, speed: torch.Tensor) -> torch.Tensor:
        x = obs.float() * (1.0 / 255.0) if obs.dtype == torch.uint8 else obs.float()
        B, n = x.shape[0], self.num_experts
        if n > 1:
            x = x.repeat(1, n, 1, 1)
        h = self.conv(x).reshape(B, n, self.feat)
        s = (speed.float().reshape(B, 1, 1) / V_SCALE).expand(B, n, 1)
        h = torch.cat([self.dropout(h), s, s * s], -1)  # [B, N, F+2]
        h = self.dropout(torch.nn.functional.silu(torch.einsum("bnf,nfh->bnh", h, self.w1) + self.b1))
        return torch.tanh(torch.einsum("bnh,nhd->bnd", h, self.w2) + self.b2)

    # -- per-expert parameters <-> banks ---------------------------------------------------------
    def expert_state(self, i: int) -> dict[str, torch.Tensor]:
        """Parameters of expert ``i`` as the state dict of a one-expert bank."""
        out = {}
        for k, v in self.state_dict().items():
            if k.startswith("conv."):
                out[k] = v.reshape(self.num_experts, -1, *v.shape[1:])[i].clone() if v.ndim > 1 else \
                    v.reshape(self.num_experts, -1)[i].clone()
            else:
                out[k] = v[i:i + 1].clone()
        return out

    @classmethod
    def stack(cls, states: Sequence[dict[str, torch.Tensor]], latent_dim: int, hidden: int) -> "EncoderBank":
        bank = cls(len(states), latent_dim, hidden)
        merged = {k: torch.cat([s[k] for s in states], 0) for k in states[0]}
        bank.load_state_dict(merged)
        return bank


# -- tanh-squashed diagonal Gaussian ----------------------------------------------------------
def _atanh(z: torch.Tensor) -> torch.Tensor:
    z = z.clamp(-1.0 + _EPS, 1.0 - _EPS)
    return 0.5 * (torch.log1p(z) - torch.log1p(-z))


def squashed_log_density(z: torch.Tensor, mu: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """``log p(z)`` summed over the last dim for ``atanh z ~ N(atanh mu, sigma^2)``; broadcasts."""
    zc = z.clamp(-1.0 + _EPS, 1.0 - _EPS)
    u = _atanh(zc)
    m = _atanh(mu)
    log_n = -0.5 * ((u - m) / sigma) ** 2 - torch.log(sigma) - 0.5 * math.log(2 * math.pi)
    return (log_n - torch.log1p(-zc * zc)).sum(-1)


class ExpertEnsemble:
    """The N expert intention encoders with their densities: the API the EMTS search uses.

    * ``latents(obs [B,5,84,84] uint8, speed [B] m/s) -> [B, N, d]`` (one forward for all experts)
    * ``log_density(z [B, K, d], latents [B, N, d]) -> [B, N, K]``
    * ``sample(latents [B, N, d], n, generator) -> [B, N, n, d]``
    """

    def __init__(self, bank: EncoderBank, sigma: torch.Tensor, names: Sequence[str], metadata: list[dict] | None = None):
        self.bank = bank.eval()
        for p in self.bank.parameters():
            p.requires_grad_(False)
        self.sigma = sigma.float().reshape(bank.num_experts, bank.latent_dim)  # [N, d], in atanh space
        self.names = list(names)
        self.metadata = metadata or []

    num_experts = property(lambda self: self.bank.num_experts)
    latent_dim = property(lambda self: self.bank.latent_dim)

    @classmethod
    def load(cls, paths: Sequence[str | Path]) -> "ExpertEnsemble":
        encs = [load_encoder(p) for p in paths]
        if not encs:
            raise UserError("an expert ensemble needs at least one encoder checkpoint")
        d, h = encs[0].bank.latent_dim, encs[0].bank.hidden
        for p, e in zip(paths, encs):
            if (e.bank.latent_dim, e.bank.hidden) != (d, h):
                raise UserError(f"encoder {p} has latent_dim={e.bank.latent_dim}, hidden={e.bank.hidden}; "
                                f"the first has {d}, {h}: an ensemble needs one architecture")
        dec = {e.metadata[0].get("decoder_sha") for e in encs}
        if len(dec) > 1:
            raise UserError(f"encoders {list(map(str, paths))} were trained against different skill decoders")
        bank = EncoderBank.stack([e.bank.expert_state(0) for e in encs], d, h)
        return cls(bank, torch.cat([e.sigma for e in encs], 0), [e.names[0] for e in encs], [e.metadata[0] for e in encs])

    @classmethod
    def load_default(cls) -> "ExpertEnsemble":
        """The shipped encoders of :data:`DEFAULT_EXPERTS` (``emts/assets/experts/``)."""
        paths = [default_checkpoint(n) for n in DEFAULT_EXPERTS]
        missing = [str(p) for p in paths if not p.is_file()]
        if missing:
            raise UserError(f"shipped expert encoders missing: {', '.join(missing)}; train them with `emts experts train`")
        return cls.load(paths)

    # -- the search's calls ------------------------------------------------------------------------
    @torch.no_grad()
    def latents(self, obs, speed) -> torch.Tensor:
        obs = torch.as_tensor(np.asarray(obs) if not torch.is_tensor(obs) else obs)
        speed = torch.as_tensor(speed, dtype=torch.float32).reshape(-1)
        if obs.ndim == 3:
            obs = obs[None]
        if obs.shape[1:] != (5, 84, 84):
            raise ValueError(f"observations must be [B, 5, 84, 84], got {tuple(obs.shape)}")
        if speed.numel() == 1 and obs.shape[0] > 1:
            speed = speed.expand(obs.shape[0])
        return self.bank(obs, speed)

    def log_density(self, z: torch.Tensor, latents: torch.Tensor) -> torch.Tensor:
        """``log pi_n(z_k | o)``: z ``[B, K, d]``, latents ``[B, N, d]`` -> ``[B, N, K]``."""
        z = torch.as_tensor(z, dtype=torch.float32)
        mu = torch.as_tensor(latents, dtype=torch.float32)
        sig = self.sigma.to(z.device)[None, :, None, :]  # [1, N, 1, d]
        return squashed_log_density(z[:, None, :, :], mu[:, :, None, :], sig)

    def sample(self, latents: torch.Tensor, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """``n`` samples per expert: ``[B, N, d]`` -> ``[B, N, n, d]`` in (-1, 1)^d."""
        mu = torch.as_tensor(latents, dtype=torch.float32)
        B, N, d = mu.shape
        eps = torch.randn((B, N, n, d), generator=generator, dtype=mu.dtype, device=mu.device)
        u = _atanh(mu)[:, :, None, :] + eps * self.sigma.to(mu.device)[None, :, None, :]
        return torch.tanh(u).clamp(-1.0 + _EPS, 1.0 - _EPS)


# -- checkpoints ------------------------------------------------------------------------------
def save_encoder(path: str | Path, bank: EncoderBank, sigma: torch.Tensor, metadata: dict[str, Any]) -> None:
    """A one-expert checkpoint: the network, its fitted spread and its metadata (JSON)."""
    from emts.utils.io import save_checkpoint

    if bank.num_experts != 1:
        raise ValueError("save one expert per checkpoint")
    tensors = {**bank.state_dict(), "sigma": sigma.reshape(1, bank.latent_dim).float()}
    meta = {"kind": CHECKPOINT_KIND, "latent_dim": bank.latent_dim, "hidden": bank.hidden, **metadata}
    save_checkpoint(path, tensors, meta)


def load_encoder(path: str | Path) -> ExpertEnsemble:
    """One encoder checkpoint as a one-expert ensemble; bad files raise UserError."""
    from emts.utils.io import load_checkpoint

    tensors, meta = load_checkpoint(path, kind=CHECKPOINT_KIND)
    try:
        bank = EncoderBank(1, int(meta["latent_dim"]), int(meta["hidden"]))
        sigma = tensors.pop("sigma")
        bank.load_state_dict(tensors)
    except (KeyError, RuntimeError) as exc:
        raise UserError(f"checkpoint {path} does not match the expert-encoder architecture ({type(exc).__name__}); "
                        "re-train it with this version of emts") from None
    if not all(torch.isfinite(v).all() for v in bank.state_dict().values()) or not torch.isfinite(sigma).all():
        raise UserError(f"checkpoint {path} holds NaN/inf values; re-train it")
    return ExpertEnsemble(bank, sigma, [meta.get("expert", Path(path).stem)], [meta])


# -- the frozen skill decoder the encoders are trained against --------------------------------
def decoder_sha(decoder) -> str:
    h = hashlib.sha256()
    for k, v in sorted(decoder.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def freeze_decoder(decoder):
    decoder.eval()
    for p in decoder.parameters():
        p.requires_grad_(False)
    return decoder


def resolve_decoder(path: str | None = None):
    """The frozen skill decoder: the shipped one, or the one in a skill-VAE checkpoint."""
    try:
        from emts.skills.vae import load_default_decoder, load_skill_model
    except ImportError:
        raise UserError("the skill decoder (emts.skills) is not available in this build") from None
    dec = load_skill_model(path).decoder if path else load_default_decoder()
    return freeze_decoder(dec)


# -- windows of demonstrations and their best-fit latents ---------------------------------------
@dataclass
class Windows:
    obs: torch.Tensor  # uint8 [M, 5, 84, 84]
    speed: torch.Tensor  # float32 [M]
    actions: torch.Tensor  # float32 [M, T, 2]
    scenario: np.ndarray  # str [M]
    seed: np.ndarray  # int [M]
    t: np.ndarray  # int [M]

    def __len__(self) -> int:
        return int(self.speed.shape[0])

    def subset(self, idx) -> "Windows":
        idx = np.asarray(idx)
        ti = torch.as_tensor(idx, dtype=torch.long)
        return Windows(self.obs[ti], self.speed[ti], self.actions[ti], self.scenario[idx], self.seed[idx], self.t[idx])


def _batched(n: int, bs: int):
    for i in range(0, n, bs):
        yield slice(i, min(i + bs, n))



def oracle_latents(decoder, w: Windows, starts: int = 4, steps: int = 150, init: torch.Tensor | None = None,
                   seed: int = 0, bs: int = 4096) -> tuple[torch.Tensor, torch.Tensor]:
    """Best latent per window by gradient descent through the frozen decoder: ``(z* [M, d], mse [M])``."""
    g = torch.Generator().manual_seed(seed)
    d = decoder.latent_dim
    zs, ms = [], []
    for s in _batched(len(w), bs):
        n = s.stop - s.start
        inits = [torch.zeros(n, d)] + [torch.randn(n, d, generator=g) * 0.8 for _ in range(starts - 1)]
        if init is not None:
            inits[-1] = _atanh(init[s].clone())
        u = torch.stack(inits, 0).clone().requires_grad_(True)  # [S, n, d]
        v0 = w.speed[s].expand(len(inits), n)
        target = w.actions[s].expand(len(inits), *w.actions[s].shape)
        opt = torch.optim.Adam([u], lr=0.1)
        for k in range(steps):
            if k == steps * 2 // 3:
                for gr in opt.param_groups:
                    gr["lr"] = 0.02
            opt.zero_grad()
            z = torch.tanh(u)
            loss = (decoder.actions(z.reshape(-1, d), v0.reshape(-1)).reshape(target.shape) - target).pow(2).mean((-1, -2))
            loss.sum().backward()
            opt.step()
        with torch.no_grad():
            z = torch.tanh(u)
            mse = (decoder.actions(z.reshape(-1, d), v0.reshape(-1)).reshape(target.shape) - target).pow(2).mean((-1, -2))
            best = mse.argmin(0)
            zs.append(z[best, torch.arange(n)])
            ms.append(mse[best, torch.arange(n)])
    return (torch.cat(zs), torch.cat(ms)) if zs else (torch.zeros((0, d)), torch.zeros(0))
