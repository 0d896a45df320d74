"""EfficientImitate (Yin et al. 2022) on the shared search and learner (REFERENCE §5).

* acting: per-step ``[throttle, steer]`` (tanh-Gaussian, like smz-continuous); each new node gets
  ``K - K_bc`` children sampled from the policy head and ``K_bc`` from the behaviour-cloning head,
  with a uniform prior;
* reward: the network's discriminator head ``D(s, a)``; search and value targets use
  ``-log(1 - sigmoid(D)) = softplus(D)`` (the env reward is not used);
* batches: ``1 - expert_fraction`` agent replay + ``expert_fraction`` expert demonstrations
  (the datasets of ``emts experts collect``; generated in memory on the toy task);
* losses: the usual value / policy unroll loss (the expert half has value targets only), plus
  GAIL's BCE on ``D(h(o), a)`` (expert -> 1, agent -> 0) with a gradient penalty on the expert
  inputs, and behaviour cloning of the bc head on the expert half.

Value targets are recomputed per batch with the current discriminator: n-step sums of
``softplus(D)`` at the stored (observation, action) pairs, bootstrapped with the stored root
search values (agent) or the network's value (experts, which have no search).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from emts.errors import UserError
from emts.networks.muzero import MuZeroNet, NetworkConfig
from emts.observation import IMAGE_REPLAY_KEY, Observation, concat
from emts.training.adapters import ContinuousActionAdapter, RootChildren, _zeros, sample_mixture
from emts.training.targets import UnrollBatch, _value_targets, make_unroll_batch

ACTION_CLIP = 0.999  # demonstration actions at +-1 have no tanh-Gaussian density


def imitation_reward(d_logit: Tensor | np.ndarray):
    """``-log(1 - sigmoid(D)) = softplus(D)``: >= 0, increasing in D (0.693 at D = 0)."""
    if isinstance(d_logit, np.ndarray):
        return np.logaddexp(0.0, d_logit)
    return F.softplus(d_logit)


class EfficientImitateAdapter(ContinuousActionAdapter):
    """smz-continuous actions; children from the policy and the bc head, uniform prior."""

    name = "efficient-imitate"

    def __init__(self, bc_fraction: float = 0.5):
        self.bc_fraction = float(bc_fraction)

    def network_config(self, base: NetworkConfig) -> NetworkConfig:
        return dataclasses.replace(super().network_config(base), reward_head="discriminator", bc_head=True)

    def split(self, k: int) -> tuple[int, int]:
        k_bc = min(max(int(round(self.bc_fraction * k)), 0), k)
        if k >= 2 and self.bc_fraction > 0:
            k_bc = min(max(k_bc, 1), k - 1)
        return k - k_bc, k_bc

    def _children(self, net: MuZeroNet, policy: Tensor, bc: Tensor | None, k: int, gen):
        spec = net.policy_spec
        k_pi, k_bc = self.split(k)
        parts = [sample_mixture(policy, spec.num_components, spec.action_dim, k_pi, gen, spec.squash)]
        if k_bc:
            parts.append(sample_mixture(bc if bc is not None else policy, spec.num_components, spec.action_dim, k_bc,
                                        gen, spec.squash))
        return torch.cat(parts, 1).numpy(), _zeros(policy.shape[0], k), None

    def root_children(self, net, out, obs, k, gen, rng, params):
        actions, logits, valid = self._children(net, out.policy, out.bc_policy, k, gen)
        return RootChildren(actions, logits, valid)

    def expand(self, net, out, k, gen):
        return self._children(net, out.policy, out.bc_policy, k, gen)


# -- demonstrations ------------------------------------------------------------------------------
@dataclasses.dataclass
class Demos:
    """Concatenated demonstration steps: ``obs [N, C, H, W] uint8``, ``actions [N, 2]``, ``end [N]``
    (exclusive end index of each step's episode)."""

    obs: np.ndarray
    actions: np.ndarray
    end: np.ndarray

    @classmethod
    def from_episodes(cls, episodes: list[tuple[np.ndarray, np.ndarray]]) -> "Demos":
        obs, acts, ends, n = [], [], [], 0
        for o, a in episodes:
            if len(a) == 0:
                continue
            obs.append(np.asarray(o, np.uint8))
            acts.append(np.clip(np.asarray(a, np.float32).reshape(-1, 2), -ACTION_CLIP, ACTION_CLIP))
            n += len(a)
            ends.append(np.full(len(a), n, np.int64))
        if not acts:
            raise UserError("the expert demonstrations hold no steps; rerun `emts experts collect`")
        return cls(np.concatenate(obs), np.concatenate(acts), np.concatenate(ends))

    def __len__(self) -> int:
        return len(self.actions)


def toy_demos(toy_cfg, episodes: int, seed_start: int = 3_000_000) -> Demos:
    """Per-step demonstrations of the toy task's three stand-in experts (throttle, steer_0 of
    their good skill at every step), generated in memory."""
    from emts.training.toy import ToyExperts, ToyLaneEnv, decode_obs, good_latent

    ex = ToyExperts(toy_cfg)
    env = ToyLaneEnv(toy_cfg)
    out = []
    for i in range(episodes):
        e = i % 3
        obs, _ = env.reset(seed=seed_start + i)
        frames, acts = [], []
        while True:
            z = good_latent(decode_obs(obs[None], toy_cfg), ex._throttle[e], ex._gain[e])[0] + ex._offset[e]
            a = z[:2].clamp(-1.0, 1.0).numpy().astype(np.float64)
            frames.append(obs)
            acts.append(a)
            obs, _, term, trunc, _ = env.step(a)
            if term or trunc:
                break
        out.append((np.stack(frames), np.stack(acts)))
    return Demos.from_episodes(out)


def demo_roots(dirs: tuple[str, ...], scenario: str) -> list[Path]:
    """The dataset dirs to read (``dirs``, or all of ``runs/experts/data/*/<scenario>/``); UserError if none."""
    from emts.experts.dataset import DEMO_ROOT, MANIFEST
    from emts.experts.minari_io import find_minari

    roots = [Path(d) for d in dirs] or sorted(p.parent for p in DEMO_ROOT.glob(f"*/{scenario}/{MANIFEST}"))
    hint = ("run `emts experts collect` first (datasets go to runs/experts/data/<expert>/<scenario>/) or pass "
            "--imitation.data '[DIR, ...]'")
    if not roots:
        raise UserError(f"--algo efficient-imitate needs expert demonstrations for {scenario} and none were found; {hint}")
    for root in roots:
        if not (root / MANIFEST).is_file() and find_minari(root) is None:
            raise UserError(f"config key 'imitation.data': {root} is not an expert dataset; {hint}")
    return roots


def dataset_demos(dirs: tuple[str, ...], scenario: str, protocol: str = "strict") -> Demos:
    """The demonstrations of ``scenario`` recorded under ``protocol``: from ``dirs`` (each must
    match), else every matching dataset under runs/experts/data/ (others are passed over)."""
    from emts.experts.demos import load_demonstrations

    episodes, other = [], []
    for root in demo_roots(dirs, scenario):
        ds = load_demonstrations(root)  # npz or Minari
        if ds.scenario != scenario:
            raise UserError(f"config key 'imitation.data': {root} holds {ds.scenario} demonstrations, this run trains "
                            f"on {scenario}")
        recorded = (ds.manifest.get("env_config") or {}).get("protocol", "strict")
        if recorded != protocol:
            if dirs:
                raise UserError(f"config key 'imitation.data': {root} was recorded under the {recorded} protocol, "
                                f"this run trains under {protocol}")
            other.append(str(root))
            continue
        for ep in ds:
            episodes.append((ep["obs"], ep["actions"]))
    if not episodes and other:
        raise UserError(f"--algo efficient-imitate needs {scenario} demonstrations recorded under the {protocol} "
                        f"protocol; {', '.join(other)} were recorded under another: run `emts experts collect ... "
                        f"--env.protocol {protocol}` into another folder")
    return Demos.from_episodes(episodes)


# -- batches ---------------------------------------------------------------------------------------
@torch.no_grad()
def _net_rewards_values(net: MuZeroNet, obs: np.ndarray, actions: np.ndarray, chunk: int = 512
                        ) -> tuple[np.ndarray, np.ndarray]:
    """softplus(D(h(o), a)) and the network value of observations [n] (no grad, eval mode)."""
    was = net.training
    net.eval()
    rs, vs = [], []
    for i in range(0, len(obs), chunk):
        out = net.initial_inference(torch.from_numpy(np.ascontiguousarray(obs[i:i + chunk])))
        d = net.reward_logits(out.state, torch.from_numpy(np.ascontiguousarray(actions[i:i + chunk], np.float32)))
        rs.append(imitation_reward(d[:, 0]).numpy())
        vs.append(out.value.numpy())
    if was:
        net.train()
    return (np.concatenate(rs) if rs else np.zeros(0, np.float32)), (np.concatenate(vs) if vs else np.zeros(0, np.float32))


def _needed(pos: np.ndarray, end: np.ndarray, unroll: int, n: int, bootstrap: bool) -> np.ndarray:
    """Flat indices whose reward (and, if ``bootstrap``, value) the targets of unrolls at ``pos`` read."""
    at = pos[:, None] + np.arange(unroll + 1)  # [B, J+1]
    idx = at[..., None] + np.arange(n + (1 if bootstrap else 0))  # [B, J+1, n(+1)]
    return np.unique(idx[idx < end[:, None, None]])


class Imitation:
    """Expert data, batch mixing and the extra loss terms of one EfficientImitate run."""

    def __init__(self, cfg, net: MuZeroNet, adapter, demos: Demos):
        if cfg.learner.consistency_weight > 0:
            raise UserError("--learner.consistency_weight is not available with efficient-imitate (its batches mix in "
                            "demonstration windows, which carry no later observations); set it to 0")
        if cfg.targets.reanalyse_fraction > 0:
            raise UserError("--targets.reanalyse_fraction is not available with efficient-imitate (its batches mix in "
                            "demonstration windows, which have no stored search to redo); set it to 0")
        self.cfg = cfg
        self.net = net
        self.adapter = adapter
        self.demos = demos
        self.k = adapter.num_children(cfg.search.num_samples)
        self.n_agent = 0  # rows [0, n_agent) of the last batch are agent data, the rest expert data

    # the Extension protocol (emts.training.algorithms): batches and loss terms
    def sample_batch(self, replay, batch_size: int, rng: np.random.Generator) -> UnrollBatch:
        t = self.cfg.targets
        n_exp = int(round(self.cfg.imitation.expert_fraction * batch_size))
        n_exp = min(max(n_exp, 1), batch_size - 1) if batch_size >= 2 else n_exp
        n_ag = batch_size - n_exp
        agent = self._agent_batch(replay, replay.sample_positions(n_ag, rng), t)
        expert = self._expert_batch(rng.integers(0, len(self.demos), n_exp), t)
        self.n_agent = n_ag
        obs = concat([agent.obs, expert.obs])
        rest = (None if a is None else np.concatenate([a, b]) for a, b in zip(agent[1:], expert[1:]))
        return UnrollBatch(obs, *rest)

    def _agent_batch(self, replay, pos: np.ndarray, t) -> UnrollBatch:
        d = replay.data
        pos = np.asarray(pos, np.int64)
        need = _needed(pos, d["traj_end"][pos], t.unroll_steps, t.td_steps, bootstrap=False)
        rew = np.zeros(replay.capacity, np.float32)
        rew[need], _ = _net_rewards_values(self.net, d[IMAGE_REPLAY_KEY][need], d["action"][need])
        proxy = SimpleNamespace(data={**d, "reward": rew}, capacity=replay.capacity)
        return make_unroll_batch(proxy, pos, t.unroll_steps, t.discount, t.td_steps, "visits")

    def _expert_batch(self, pos: np.ndarray, t) -> UnrollBatch:
        dm, j_, n = self.demos, t.unroll_steps, t.td_steps
        pos = np.asarray(pos, np.int64)
        end = dm.end[pos]
        need = _needed(pos, end, j_, n, bootstrap=True)
        rew = np.zeros(len(dm), np.float32)
        val = np.zeros(len(dm), np.float32)
        rew[need], val[need] = _net_rewards_values(self.net, dm.obs[need], dm.actions[need])
        proxy = SimpleNamespace(data={"reward": rew, "root_value": val}, capacity=len(dm))
        at = pos[:, None] + np.arange(j_ + 1)
        shape = at.shape
        terminal = np.ones(shape, bool)  # a demonstration ends its episode
        values, value_mask = _value_targets(proxy, at, np.broadcast_to(end[:, None], shape), terminal,
                                            np.zeros(shape), t.discount, n)
        b, a = len(pos), dm.actions.shape[1]
        step = np.minimum(at[:, :j_], (end - 1)[:, None])
        return UnrollBatch(
            obs=Observation(dm.obs[pos]), actions=dm.actions[step], rewards=np.zeros((b, j_), np.float32),
            reward_mask=np.zeros((b, j_), np.float32), values=values, value_mask=value_mask,
            children=np.zeros((b, j_ + 1, self.k, a), np.float32), policy=np.zeros((b, j_ + 1, self.k), np.float32),
            policy_mask=np.zeros((b, j_ + 1), np.float32), expert_latents=None, positions=-1 - pos)

    def loss_terms(self):
        return [self.discriminator_and_bc_loss]

    def discriminator_and_bc_loss(self, net: MuZeroNet, batch, steps) -> dict[str, Tensor]:
        ic = self.cfg.imitation
        na = self.n_agent
        state = steps.outs[0].state
        a0 = batch.actions[:, 0].float()
        b = state.shape[0]
        labels = torch.zeros(b)
        labels[na:] = 1.0
        d = net.reward_logits(state, a0)[:, 0]
        disc = F.binary_cross_entropy_with_logits(d, labels)
        # gradient penalty on the expert inputs (s, a) of D
        s_e = state[na:].detach().requires_grad_(True)
        a_e = a0[na:].detach().requires_grad_(True)
        d_e = net.reward_logits(s_e, a_e)[:, 0]
        gs, ga = torch.autograd.grad(d_e.sum(), (s_e, a_e), create_graph=True)
        gp = (gs.pow(2).sum(-1) + ga.pow(2).sum(-1)).mean()
        bc_params = steps.outs[0].bc_policy[na:]
        bc = -net.policy_log_prob(bc_params, a0[na:, None, :].clamp(-ACTION_CLIP, ACTION_CLIP)).mean()
        return {"disc": ic.disc_weight * disc, "disc_gp": ic.gp_weight * gp, "bc": ic.bc_weight * bc}


__all__ = ["EfficientImitateAdapter", "Imitation", "Demos", "imitation_reward", "toy_demos", "dataset_demos"]
