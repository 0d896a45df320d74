"""MuZero-style model ``(h, g, f)`` shared by EMTS and all baselines.

* representation ``s_0 = h(o)``: strided 3x3 convolutions over the stacked bird's-eye view
  (uint8 ``[B, C*stack, 84, 84]`` scaled to ``[0, 1]``) down to ~6x6, residual blocks at that
  resolution, a linear projection to ``state_dim`` and a normalisation of the hidden state
  (LayerNorm without affine, or MuZero's per-sample min-max scaling to ``[0, 1]``).
* dynamics ``r_k, s_k = g(s_{k-1}, a_k)``: residual MLP on ``[s, a]`` (``a`` the latent skill
  ``z`` or a continuous action; a discrete action enters through an embedding, which equals
  a linear layer on its one-hot), followed by the same normalisation.
* prediction ``p_k, v_k = f(s_k)``: an MLP whose last layer is *one* fused linear layer giving
  the value logits, the reward logits (the reward of the transition that led to ``s_k``: it
  is predicted from ``s_k``, like EfficientZero's value prefix), the policy parameters and,
  optionally, a behaviour-cloning policy (EfficientImitate).

Hot-path design: ``recurrent_inference`` at batch 1 is ~20 small tensor ops, no module calls,
no distribution objects. Policies are returned as raw flat tensors laid out as described by
:class:`~emts.networks.distributions.PolicySpec`; :meth:`MuZeroNet.sample_children` and
:meth:`MuZeroNet.policy_distribution` consume them.

Value and reward are categorical over ``[-S, S]`` after MuZero's scaling transform (see
:mod:`emts.networks.support`). With ``reward_head="discriminator"`` the reward head is a single
logit ``D(s, a)`` (EfficientImitate's GAIL discriminator, trained by the learner) and the
reward used for search is ``-log(1 - sigmoid(D)) = softplus(D)``.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any, Mapping, NamedTuple

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor

from emts.config import from_dict, param, to_dict
from emts.errors import UserError
from emts.networks import distributions as D
from emts.networks.support import EPS, support_vector
from emts.observation import Observation

CHECKPOINT_KIND = "muzero_net"
CHECKPOINT_FORMAT = 1
_RESERVED_METADATA = ("kind", "format_version", "network_config")


@dataclasses.dataclass(frozen=True)
class NetworkConfig:
    """Architecture of :class:`MuZeroNet` (stored in every checkpoint)."""

    obs_channels: int = param(5, "channels of one bird's-eye-view frame", low=1, high=64)
    frame_stack: int = param(1, "frames stacked along the channel axis (input has obs_channels*frame_stack channels)", low=1, high=16)
    obs_height: int = param(84, "observation height in pixels", low=8, high=512)
    obs_width: int = param(84, "observation width in pixels", low=8, high=512)
    action_kind: str = param("continuous", "continuous: mixture policy over a bounded latent/action; discrete: logits over num_actions",
                             choices=("continuous", "discrete"))
    action_dim: int = param(3, "dimension of the continuous action / latent skill z", low=1, high=64)
    num_actions: int = param(49, "number of discrete actions (discrete kind only)", low=2, high=4096)
    num_components: int = param(3, "Gaussian mixture components M of the continuous policy", low=1, high=32)
    squash: bool = param(True, "tanh-squash the continuous policy into (-1, 1)^action_dim")
    hidden_channels: int = param(64, "channels of the representation's convolutions", low=4, high=512)
    downsample_steps: int = param(4, "stride-2 convolutions in the representation (84 -> 6 with 4)", low=1, high=6)
    num_res_blocks: int = param(1, "residual conv blocks at the lowest resolution", low=0, high=16)
    state_dim: int = param(256, "size of the hidden state vector s", low=8, high=4096)
    hidden_dim: int = param(256, "width of the dynamics and prediction MLPs", low=8, high=4096)
    num_dynamics_blocks: int = param(1, "residual MLP blocks in the dynamics (the first takes the action)", low=1, high=8)
    speed_input: bool = param(False, "give the representation h the ego speed besides the view ([v/10, (v/10)^2], "
                              "v in m/s, next to the conv features), as the skill decoder and the expert encoders get it")
    progress_input: bool = param(False, "give the representation h the episode's progress besides the view: [time left / time "
                                 "limit, route left] in [0, 1], so the value can see a timeout coming (time-aware value, "
                                 "Pardo et al. 2018)")
    action_embedding: int = param(0, "continuous actions: 0 feeds the raw D-dim action next to the state into the dynamics; "
                                  "E > 0 feeds E features 2*tanh(W a + b) instead (random-feature init, learned), so the "
                                  "action carries a real share of the dynamics' input", low=0, high=4096)
    state_norm: str = param("layernorm", "hidden-state normalisation: layernorm (no affine) or minmax (MuZero, to [0, 1])",
                            choices=("layernorm", "minmax"))
    support_size: int = param(20, "value/reward support [-S, S] after h(x) (S=20 covers |x| <= 422)", low=1, high=600)
    reward_head: str = param("support", "support: categorical reward; discriminator: one logit D(s,a), reward softplus(D)",
                             choices=("support", "discriminator"))
    bc_head: bool = param(False, "add a behaviour-cloning policy head (EfficientImitate)")
    mean_bound: float = param(5.0, "soft bound |mu| <= mean_bound on the (pre-tanh) component means", low=0.1, high=100.0)
    log_std_min: float = param(-5.0, "soft lower bound of the components' log std", low=-20.0, high=5.0)
    log_std_max: float = param(1.0, "soft upper bound of the components' log std", low=-20.0, high=5.0)
    init_log_std: float = param(0.0, "log std of the policy components at initialisation", low=-20.0, high=5.0)
    logit_bound: float = param(15.0, "soft bound |logit| <= logit_bound on mixture weights and discrete logits", low=1.0, high=100.0)

    def validate(self) -> None:
        if not self.log_std_min < self.init_log_std < self.log_std_max:
            raise UserError(f"network config: need log_std_min < init_log_std < log_std_max, got "
                            f"{self.log_std_min}, {self.init_log_std}, {self.log_std_max}")
        if self.action_embedding and self.action_kind == "discrete":
            raise UserError("network config: action_embedding applies to continuous actions; discrete actions "
                            "already enter the dynamics through a learned embedding (set it to 0)")

    @property
    def in_channels(self) -> int:
        return self.obs_channels * self.frame_stack

    @property
    def latent_hw(self) -> tuple[int, int]:
        h, w = self.obs_height, self.obs_width
        for _ in range(self.downsample_steps):
            h, w = (h - 1) // 2 + 1, (w - 1) // 2 + 1
        return h, w

    @property
    def policy_spec(self) -> D.PolicySpec:
        return D.PolicySpec(self.action_kind, self.num_components, self.action_dim, self.num_actions, self.squash)

    @property
    def support_bins(self) -> int:
        return 2 * self.support_size + 1


class NetOutput(NamedTuple):
    """One model step. ``B`` batch, ``S`` state_dim, ``L = 2*support_size+1``, ``P`` policy params."""

    state: Tensor                 # [B, S] normalised hidden state s_k
    value: Tensor                 # [B] scalar value h^-1(E[support])
    value_logits: Tensor          # [B, L]
    reward: Tensor                # [B] scalar reward of the step into s_k (zeros from initial_inference)
    reward_logits: Tensor | None  # [B, L] support logits, or [B, 1] discriminator logit; None from initial_inference
    policy: Tensor                # [B, P] flat policy parameters (layout: NetworkConfig.policy_spec)
    bc_policy: Tensor | None      # [B, P] behaviour-cloning policy, when config.bc_head


SPEED_FEATURES = 2  # [v/10, (v/10)^2] with speed_input
PROGRESS_FEATURES = 2  # [time left / time limit, route left] with progress_input


def _speed_features(v: Tensor) -> Tensor:
    u = v.reshape(-1, 1) * (1.0 / 10.0)
    return torch.cat((u, u * u), 1)


# The representation's inputs besides the image (emts.observation.Observation fields), in the
# order they join the conv features: (config flag, field, number of features, features [B, F]).
EXTRA_INPUTS = (
    ("speed_input", "speed", SPEED_FEATURES, _speed_features),
    ("progress_input", "progress", PROGRESS_FEATURES, lambda p: p.reshape(-1, PROGRESS_FEATURES)),
)


def scale_gradient(x: Tensor, scale: float) -> Tensor:
    """Identity forward, gradient multiplied by ``scale`` (MuZero scales dynamics gradients by 0.5)."""
    return x * scale + x.detach() * (1.0 - scale)


class _ResBlock(nn.Module):
    def __init__(self, channels: int):
        super().__init__()
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1)
        nn.init.zeros_(self.conv2.weight)  # each block starts as the identity (no batch norm needed)
        nn.init.zeros_(self.conv2.bias)

    def forward(self, x: Tensor) -> Tensor:
        return F.relu(x + self.conv2(F.relu(self.conv1(x))))


class MuZeroNet(nn.Module):
    """Representation, dynamics and prediction networks. See the module docstring."""

    def __init__(self, config: NetworkConfig | None = None):
        super().__init__()
        cfg = from_dict(NetworkConfig, to_dict(config or NetworkConfig()))  # validates ranges too
        self.config = cfg
        self.policy_spec = cfg.policy_spec
        self._discrete = cfg.action_kind == "discrete"
        self._minmax = cfg.state_norm == "minmax"
        self._disc_reward = cfg.reward_head == "discriminator"
        s, hd, c = cfg.state_dim, cfg.hidden_dim, cfg.hidden_channels

        # representation
        convs: list[nn.Module] = []
        cin = cfg.in_channels
        for i in range(cfg.downsample_steps):
            cout = c if i > 0 or cfg.downsample_steps == 1 else max(c // 2, 1)
            convs += [nn.Conv2d(cin, cout, 3, stride=2, padding=1), nn.ReLU(inplace=True)]
            cin = cout
        convs += [_ResBlock(c) for _ in range(cfg.num_res_blocks)]
        self.repr_conv = nn.Sequential(*convs)
        # channels-last weights: oneDNN's CPU convolutions run ~1.4x faster forward + backward at
        # batch 64 (measured; the outputs agree to float rounding). Checkpoints store contiguous copies.
        self.repr_conv.to(memory_format=torch.channels_last)
        # bfloat16 autocast of these convolutions (runtime numerics, not part of the checkpoint):
        # where the CPU has native bf16 (AMX / AVX-512 BF16) a learner update at batch 64 takes
        # about half the time; set by emts.training.build.new_network from TrainConfig.conv_bf16.
        self.conv_bf16 = False
        lh, lw = cfg.latent_hw
        self.repr_fc = nn.Linear(c * lh * lw + sum(n for flag, _, n, _ in EXTRA_INPUTS if getattr(cfg, flag)), s)

        # dynamics: block 0 takes the action
        if self._discrete:
            self.dyn_in = nn.Linear(s, hd, bias=False)
            self.dyn_action = nn.Embedding(cfg.num_actions, hd)  # == Linear on one-hot, bias folded in
            nn.init.uniform_(self.dyn_action.weight, -1.0 / math.sqrt(s), 1.0 / math.sqrt(s))
        elif cfg.action_embedding:
            # Why: next to S layer-normed state entries (variance 1 each), D raw action inputs of
            # magnitude < 1 carry ~D / (3 S) of the first layer's input variance (0.4 % at
            # D = 3, S = 256): the model starts action-blind and, on data where the executed
            # skill varies little, stays so. E features of variance ~2 carry ~E / (E + S / 2).
            e = cfg.action_embedding
            self.dyn_action = nn.Linear(cfg.action_dim, e)
            with torch.no_grad():
                nn.init.normal_(self.dyn_action.weight, std=2.0)
                nn.init.uniform_(self.dyn_action.bias, -1.0, 1.0)
            self.dyn_in = nn.Linear(s + e, hd)
        else:
            self.dyn_in = nn.Linear(s + cfg.action_dim, hd)
            self.dyn_action = None
        self.dyn_out = nn.Linear(hd, s)
        self.dyn_blocks = nn.ModuleList(
            nn.Sequential(nn.Linear(s, hd), nn.ReLU(), nn.Linear(hd, s)) for _ in range(cfg.num_dynamics_blocks - 1))

        # prediction: one hidden layer, one fused output layer
        pdim = self.policy_spec.param_dim
        self._nv = cfg.support_bins
        self._nr = 1 if self._disc_reward else cfg.support_bins
        self._np = pdim
        self._nbc = pdim if cfg.bc_head else 0
        self.pred_hidden = nn.Linear(s, hd)
        self.pred_out = nn.Linear(hd, self._nv + self._nr + self._np + self._nbc)

        # Soft bounds on the policy columns: out = a * tanh(raw * c) + b (elementwise vectors).
        a, b, cc = self._policy_bounds(cfg)
        self.register_buffer("_pa", a.repeat(2 if cfg.bc_head else 1), persistent=False)
        self.register_buffer("_pb", b.repeat(2 if cfg.bc_head else 1), persistent=False)
        self.register_buffer("_pc", cc.repeat(2 if cfg.bc_head else 1), persistent=False)
        self.register_buffer("_support", support_vector(cfg.support_size).clone(), persistent=False)
        # 0-d constants of h^-1: an op with a tensor operand is ~1 us cheaper than with a Python
        # float on small CPU tensors; as buffers they follow .to(device) (addcmul rejects CPU
        # scalars next to CUDA tensors).
        for name, val in (("_c_eps", EPS), ("_c_k0", 0.25 + EPS * (1.0 + EPS)), ("_c_k1", 0.5 + EPS), ("_c_two", 2.0)):
            self.register_buffer(name, torch.tensor(val), persistent=False)
        self._init_heads(cfg)

    # -- construction helpers ------------------------------------------------------------------
    @staticmethod
    def _policy_bounds(cfg: NetworkConfig) -> tuple[Tensor, Tensor, Tensor]:
        lb = cfg.logit_bound
        if cfg.action_kind == "discrete":
            n = cfg.num_actions
            return torch.full((n,), lb), torch.zeros(n), torch.full((n,), 1.0 / lb)
        m, d = cfg.num_components, cfg.action_dim
        mid = 0.5 * (cfg.log_std_max + cfg.log_std_min)
        half = 0.5 * (cfg.log_std_max - cfg.log_std_min)
        a = torch.cat([torch.full((m,), lb), torch.full((m * d,), cfg.mean_bound), torch.full((m * d,), half)])
        b = torch.cat([torch.zeros(m), torch.zeros(m * d), torch.full((m * d,), mid)])
        c = torch.cat([torch.full((m,), 1.0 / lb), torch.full((m * d,), 1.0 / cfg.mean_bound), torch.ones(m * d)])
        return a, b, c

    @torch.no_grad()
    def _init_heads(self, cfg: NetworkConfig) -> None:
        w, bias = self.pred_out.weight, self.pred_out.bias
        w.zero_()
        bias.zero_()  # value and reward start at exactly 0 (uniform logits, E[support] = 0)
        start = self._nv + self._nr
        for off in ([start, start + self._np] if cfg.bc_head else [start]):
            rows = slice(off, off + self._np)
            nn.init.normal_(w[rows], std=0.01)
            if cfg.action_kind == "continuous":
                m, d = cfg.num_components, cfg.action_dim
                # Distinct component means, else the M components stay identical forever.
                mu = torch.empty(m * d).uniform_(-1.0, 1.0)
                bias[off + m: off + m + m * d] = torch.atanh(mu / cfg.mean_bound) * cfg.mean_bound
                mid = 0.5 * (cfg.log_std_max + cfg.log_std_min)
                half = 0.5 * (cfg.log_std_max - cfg.log_std_min)
                bias[off + m + m * d: off + m + 2 * m * d] = math.atanh((cfg.init_log_std - mid) / half)

    # -- pieces ------------------------------------------------------------------------------------
    def _normalise(self, s: Tensor) -> Tensor:
        if self._minmax:
            lo, hi = torch.aminmax(s, dim=1, keepdim=True)
            return (s - lo) / (hi - lo).clamp_(min=1e-5)
        return F.layer_norm(s, (s.shape[1],))

    def represent(self, observation: Observation | Tensor, speed: Tensor | None = None,
                  progress: Tensor | None = None) -> Tensor:
        """h: an :class:`~emts.observation.Observation` (image [B, C*stack, H, W] uint8 in [0, 255]
        or float in [0, 1]; with ``speed_input`` the ego speed [B] in m/s, with ``progress_input``
        progress [B, 2]), or its image alone with ``speed`` / ``progress`` -> state [B, S]
        (inputs the network does not read are ignored)."""
        if not isinstance(observation, Observation):
            observation = Observation(observation, speed, progress)
        obs = observation.image
        cfg = self.config
        if obs.dim() != 4 or tuple(obs.shape[1:]) != (cfg.in_channels, cfg.obs_height, cfg.obs_width):
            raise ValueError(f"observation must be [B, {cfg.in_channels}, {cfg.obs_height}, {cfg.obs_width}] "
                             f"(channels-first, {cfg.frame_stack} stacked frame(s)), got {tuple(obs.shape)}")
        dtype = self.repr_fc.weight.dtype
        x = obs.to(dtype).mul_(1.0 / 255.0) if obs.dtype == torch.uint8 else obs.to(dtype)
        if self.conv_bf16 and x.device.type == "cpu":
            with torch.autocast("cpu", dtype=torch.bfloat16):
                features = self.repr_conv(x)
            features = features.to(dtype)
        else:
            features = self.repr_conv(x)
        parts = [features.flatten(1)]
        for flag, name, _, features in EXTRA_INPUTS:
            if getattr(cfg, flag):
                value = getattr(observation, name)
                if value is None:
                    raise ValueError(f"this network takes the observation's {name} ({flag}): pass it in the Observation")
                parts.append(features(torch.as_tensor(value, dtype=dtype)))
        x = parts[0] if len(parts) == 1 else torch.cat(parts, 1)
        return self._normalise(F.linear(x, self.repr_fc.weight, self.repr_fc.bias))

    def dynamics(self, state: Tensor, action: Tensor) -> Tensor:
        """g without the reward: (state [B, S], action [B, D] float or [B] int64) -> next state [B, S]."""
        if self._discrete:
            x = torch.addmm(F.embedding(action, self.dyn_action.weight), state, self.dyn_in.weight.t())
        else:
            if self.dyn_action is not None:
                action = torch.tanh(F.linear(action, self.dyn_action.weight, self.dyn_action.bias)).mul(2.0)
            x = F.linear(torch.cat((state, action), 1), self.dyn_in.weight, self.dyn_in.bias)
        s = state + F.linear(F.relu(x), self.dyn_out.weight, self.dyn_out.bias)
        for blk in self.dyn_blocks:
            s = s + blk(s)
        return self._normalise(s)

    def _heads(self, state: Tensor) -> Tensor:
        """Fused prediction output [B, L_v + L_r + P (+ P)] (raw; policy columns unbounded)."""
        hid = F.relu(F.linear(state, self.pred_hidden.weight, self.pred_hidden.bias))
        return F.linear(hid, self.pred_out.weight, self.pred_out.bias)

    def _bound_policy(self, raw: Tensor) -> Tensor:
        return torch.addcmul(self._pb, self._pa, torch.tanh(raw * self._pc))

    def _split(self, out: Tensor) -> tuple[Tensor, Tensor, Tensor | None]:
        """-> value+reward logits view, bounded policy, bounded bc policy."""
        nvr = self._nv + self._nr
        pol = self._bound_policy(out[:, nvr:])
        if self._nbc:
            return out[:, :nvr], pol[:, :self._np], pol[:, self._np:]
        return out[:, :nvr], pol, None

    def _decode(self, logits: Tensor) -> Tensor:
        """Support logits [..., L] -> scalars [...] (inlined support_to_scalar, cached support)."""
        y = torch.softmax(logits, dim=-1) @ self._support
        # h^-1 (see support.inverse_scale_transform)
        half_den = torch.addcmul(self._c_k0, y.abs(), self._c_eps).sqrt_() + self._c_k1
        d = y / half_den
        return d * (d.abs() + self._c_two)

    # -- public inference ------------------------------------------------------------------------
    def initial_inference(self, obs: Observation | Tensor, speed: Tensor | None = None,
                          progress: Tensor | None = None) -> NetOutput:
        """Root: an Observation (or its image [B, C*stack, H, W] uint8 with ``speed`` / ``progress``;
        see :meth:`represent`) -> NetOutput with reward 0 and reward_logits None."""
        state = self.represent(obs, speed, progress)
        vr, pol, bc = self._split(self._heads(state))
        v_logits = vr[:, :self._nv]
        value = self._decode(v_logits)
        return NetOutput(state, value, v_logits, torch.zeros_like(value), None, pol, bc)

    def recurrent_inference(self, state: Tensor, action: Tensor) -> NetOutput:
        """Step: (state [B, S], action [B, D] float or [B] int64) -> NetOutput of the next state."""
        nxt = self.dynamics(state, action)
        vr, pol, bc = self._split(self._heads(nxt))
        if self._disc_reward:
            v_logits, r_logits = vr[:, :self._nv], vr[:, self._nv:]
            value = self._decode(v_logits)
            reward = F.softplus(r_logits[:, 0])  # -log(1 - sigmoid(D))
        else:
            both = self._decode(vr.view(vr.shape[0], 2, self._nv))  # [B, 2]: value, reward
            value, reward = both[:, 0], both[:, 1]
            v_logits, r_logits = vr[:, :self._nv], vr[:, self._nv:]
        return NetOutput(nxt, value, v_logits, reward, r_logits, pol, bc)

    def prediction(self, state: Tensor) -> tuple[Tensor, Tensor, Tensor | None]:
        """f: state [B, S] -> (policy [B, P], value_logits [B, L], bc_policy [B, P] or None)."""
        vr, pol, bc = self._split(self._heads(state))
        return pol, vr[:, :self._nv], bc

    def reward_logits(self, state: Tensor, action: Tensor) -> Tensor:
        """Reward logits of (s, a): [B, L] support logits, or [B, 1] discriminator logit D(s, a)."""
        return self._heads(self.dynamics(state, action))[:, self._nv:self._nv + self._nr]

    def forward(self, obs: Tensor, speed: Tensor | None = None, progress: Tensor | None = None) -> NetOutput:
        return self.initial_inference(obs, speed, progress)

    # -- policies ----------------------------------------------------------------------------------
    def sample_children(self, policy: Tensor, k: int, generator: torch.Generator | None = None, *,
                        replacement: bool = False) -> tuple[Tensor, Tensor]:
        """k children per row: continuous ``(actions [B, k, D], log_prob [B, k])``; discrete
        ``(actions [B, k] int64, log_prob [B, k])`` (distinct unless ``replacement``; all actions
        when ``k >= num_actions``). See :func:`emts.networks.distributions.sample_children`."""
        return D.sample_children(self.policy_spec, policy, k, generator, replacement=replacement)

    def policy_distribution(self, policy: Tensor) -> D.GaussianMixture | D.Categorical:
        return D.policy_distribution(self.policy_spec, policy)

    def policy_log_prob(self, policy: Tensor, actions: Tensor) -> Tensor:
        """[B, n, D] (or [B, n] int64) -> [B, n]."""
        return D.policy_log_prob(self.policy_spec, policy, actions)

    # -- checkpoints -------------------------------------------------------------------------------
    def save(self, path: str | Path, metadata: Mapping[str, Any] | None = None) -> None:
        """Write weights + config (+ JSON-able ``metadata``) as a pickle-free safetensors file."""
        from emts.utils.io import save_checkpoint

        meta = dict(metadata or {})
        clash = [k for k in _RESERVED_METADATA if k in meta]
        if clash:
            raise ValueError(f"metadata keys {clash} are reserved by MuZeroNet.save")
        meta.update(kind=CHECKPOINT_KIND, format_version=CHECKPOINT_FORMAT, network_config=to_dict(self.config))
        save_checkpoint(path, self.state_dict(), meta)

    @classmethod
    def load(cls, path: str | Path, expected: NetworkConfig | None = None) -> "MuZeroNet":
        """Rebuild a network from :meth:`save`'s file; any mismatch raises UserError."""
        return cls.load_with_metadata(path, expected)[0]

    @classmethod
    def load_with_metadata(cls, path: str | Path, expected: NetworkConfig | None = None) -> tuple["MuZeroNet", dict]:
        from emts.utils.io import load_checkpoint

        tensors, meta = load_checkpoint(path, kind=CHECKPOINT_KIND)
        if meta.get("format_version") != CHECKPOINT_FORMAT:
            raise UserError(f"checkpoint {path} has network format {meta.get('format_version')!r}, this version reads "
                            f"{CHECKPOINT_FORMAT}; re-train or convert it")
        raw_cfg = meta.get("network_config")
        if not isinstance(raw_cfg, dict):
            raise UserError(f"checkpoint {path} has no network config in its metadata; re-create it")
        try:
            cfg = from_dict(NetworkConfig, raw_cfg, prefix="network_config.")
        except UserError as exc:
            raise UserError(f"checkpoint {path}: {exc}") from None
        if expected is not None and cfg != expected:
            diff = [f"{f.name}={getattr(cfg, f.name)!r} (expected {getattr(expected, f.name)!r})"
                    for f in dataclasses.fields(cfg) if getattr(cfg, f.name) != getattr(expected, f.name)]
            raise UserError(f"checkpoint {path} was built with a different network: {', '.join(diff)}")
        net = cls(cfg)
        own = net.state_dict()
        missing = sorted(set(own) - set(tensors))
        unexpected = sorted(set(tensors) - set(own))
        bad = [k for k in own if k in tensors and tuple(tensors[k].shape) != tuple(own[k].shape)]
        if missing or unexpected or bad:
            what = (f"missing {missing[0]}" if missing else f"unexpected {unexpected[0]}" if unexpected
                    else f"{bad[0]} has shape {tuple(tensors[bad[0]].shape)}, expected {tuple(own[bad[0]].shape)}")
            raise UserError(f"checkpoint {path} does not match its network config ({what}); re-create it")
        if any(not torch.isfinite(t).all() for t in tensors.values() if t.is_floating_point()):
            raise UserError(f"checkpoint {path} holds non-finite weights; use an earlier checkpoint")
        net.load_state_dict(tensors, strict=True)
        return net, meta


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


__all__ = ["NetworkConfig", "NetOutput", "MuZeroNet", "scale_gradient", "count_parameters", "CHECKPOINT_KIND"]
