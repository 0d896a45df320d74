"""Batched acting: one search over B roots, one decision per env.

``Actor.plan(obs: Observation [B], params) -> Plan`` (:class:`emts.observation.Observation`:
image, speed, progress of B decisions):

1. ``initial_inference`` on the B observations (one network call);
2. root children and prior from the action adapter (EMTS: K samples from
   ``alpha mean_n pi_n(z|o) + (1 - alpha) f(z|s)``, prior ``P_adj`` with the Sampled-MuZero
   correction; see :func:`emts.training.adapters.root_prior`); Dirichlet noise is added by the
   search when ``params.noise``;
3. ``search`` with a recurrent function that makes one batched ``recurrent_inference`` +
   ``sample_children`` call per simulation (``torch.inference_mode``, numpy in and out);
4. a child per root from the visit counts (``temperature`` 0 = greedy);
5. the chosen child mapped to env actions (EMTS: the skill decoder at the current speed ->
   ``[B, T, 2]``, executed without re-planning).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np
import torch

from emts.networks.muzero import MuZeroNet
from emts.observation import Observation, batched, progress_of, to_torch  # noqa: F401 (progress_of: also imported from here)
from emts.search import RecurrentOutput, RootOutput, SearchSettings, search, select_action
from emts.training.adapters import ActionAdapter, RootParams


class ActParams(NamedTuple):
    """Per-call acting options (schedule values at the current step)."""

    root: RootParams = RootParams()
    temperature: float = 0.0  # 0 = most visited child
    noise: bool = False  # root Dirichlet noise (self-play only)
    random_child: float = 0.0  # probability of executing a uniformly drawn valid root child (self-play only)
    simulations: int = 0  # simulations of this call (the search.simulations_start ramp); 0 = the settings' own
    value_scale: float = -1.0  # a Gumbel root's value_scale of this call (the search.value_scale ramp); < 0 = the settings'


class Plan(NamedTuple):
    """One decision for each of B envs, plus what the replay stores about its search."""

    env_actions: np.ndarray  # [B, T, 2] float64 (skills) or [B, 2] (per-step actions)
    action: np.ndarray  # [B, A] float32: the chosen child's tree action
    child_index: np.ndarray  # [B] int64
    root_value: np.ndarray  # [B] float32: mean backed-up value of the root (value-target bootstrap)
    network_value: np.ndarray  # [B] float32: the network's value of the root
    children: np.ndarray  # [B, K, A] float32
    visits: np.ndarray  # [B, K] int32
    valid: np.ndarray  # [B, K] bool
    log_p_me: np.ndarray | None  # [B, K] float32 (EMTS)
    expert_latents: np.ndarray | None  # [B, N, d] float32 (EMTS)
    root_q: np.ndarray | None = None  # [B, K] float64: Q of each root child (0 where unvisited; emts.load_agent explain())
    improved_policy: np.ndarray | None = None  # [B, K] float64: the Gumbel root's softmax(log P + sigma(Q)) (policy target)
    source: np.ndarray | None = None  # [B, K] int (EMTS): where each child came from (emts.search.emts_root.source_names)


class Actor:
    """Plans with ``net`` (kept in eval mode) and ``adapter``; owns its torch and numpy RNGs."""

    def __init__(self, net: MuZeroNet, adapter: ActionAdapter, settings: SearchSettings, seed: int = 0):
        self.net = net
        self.adapter = adapter
        self.settings = settings
        self.k = settings.num_samples
        self.gen = torch.Generator().manual_seed(int(seed))
        self.rng = np.random.default_rng(int(seed))
        self._ones: dict[int, np.ndarray] = {}

    def _recurrent_fn(self, params, rng, action: np.ndarray, embedding: np.ndarray):
        net, adapter = self.net, self.adapter
        out = net.recurrent_inference(torch.from_numpy(embedding), adapter.net_action(torch.from_numpy(action)))
        actions, logits, valid = adapter.expand(net, out, self.k, self.gen)
        b = action.shape[0]
        ones = self._ones.get(b)
        if ones is None:
            ones = self._ones[b] = np.ones(b)
        # the model predicts no episode end (MuZero): continuation 1; absorbing states are learned as value 0
        return RecurrentOutput(out.reward.numpy(), ones, logits, out.value.numpy(), actions, valid), out.state.numpy()

    def plan(self, obs: Observation, params: ActParams = ActParams(), *legacy) -> Plan:
        """B decisions from B observations (numpy; the speed is always needed: skills decode at it).

        The earlier form ``plan(image [B, C, H, W], speeds [B], params, progress [B, 2] | None)``
        is still accepted for callers outside the package."""
        if not isinstance(obs, Observation):
            speeds, params, progress = params, (legacy[0] if legacy else ActParams()), (legacy[1] if len(legacy) > 1 else None)
            obs = batched(obs, speeds, progress)
        settings = self.settings
        if params.simulations and params.simulations != settings.num_simulations:
            settings = dataclasses.replace(settings, num_simulations=int(params.simulations))
        if params.value_scale >= 0.0 and params.value_scale != settings.value_scale:
            settings = dataclasses.replace(settings, value_scale=float(params.value_scale))
        if not params.noise and (settings.root_exploration_fraction > 0.0 or settings.gumbel_scale > 0.0):
            # evaluation: no root noise, and a Gumbel root picks greedily (g = 0)
            settings = dataclasses.replace(settings, root_exploration_fraction=0.0, gumbel_scale=0.0)
        was_training = self.net.training
        self.net.eval()
        with torch.inference_mode():
            obs_t = to_torch(obs)
            out = self.net.initial_inference(obs_t)
            kids = self.adapter.root_children(self.net, out, obs_t, self.k, self.gen, self.rng, params.root)
            root = RootOutput(prior_logits=kids.prior_logits, value=out.value.numpy(), embedding=out.state.numpy(),
                              actions=kids.actions, valid=kids.valid)
            res = search(root, self._recurrent_fn, settings, self.rng)
            idx = select_action(res, params.temperature, self.rng)
            if params.random_child > 0.0:
                idx = explore_children(idx, res.root_valid, params.random_child, self.rng)
            chosen = res.children_actions[np.arange(len(idx)), idx]
            env_actions = self.adapter.env_actions(chosen, np.asarray(obs.speed, dtype=np.float64))
        if was_training:
            self.net.train()
        return Plan(env_actions=env_actions, action=chosen.astype(np.float32), child_index=idx,
                    root_value=res.root_value.astype(np.float32), network_value=out.value.numpy().astype(np.float32),
                    children=res.children_actions, visits=res.visit_counts, valid=res.root_valid,
                    log_p_me=kids.log_p_me, expert_latents=kids.expert_latents, root_q=res.root_q,
                    improved_policy=res.improved_policy, source=kids.source)

    def value_of(self, obs: Observation) -> np.ndarray:
        """The network's value [B] of B observations (bootstrap of cut episodes)."""
        with torch.inference_mode():
            return self.net.initial_inference(to_torch(obs)).value.numpy().copy()


def explore_children(idx: np.ndarray, valid: np.ndarray, fraction: float, rng: np.random.Generator) -> np.ndarray:
    """``idx [B]`` with each row replaced, with probability ``fraction``, by a valid child
    ``[B, K]`` drawn uniformly. Why: self-play otherwise executes the search's favourite, so
    the model rarely sees what the other candidate skills lead to and cannot learn to rank them.
    The stored visits (hence the policy target) are the search's, not the executed choice."""
    b, k = valid.shape
    swap = rng.random(b) < fraction
    if not swap.any():
        return idx
    out = np.array(idx, copy=True)
    for i in np.flatnonzero(swap):
        choices = np.flatnonzero(valid[i])
        if choices.size:
            out[i] = choices[rng.integers(choices.size)]
    return out


def search_settings(cfg, adapter: ActionAdapter) -> SearchSettings:
    """SearchSettings of a TrainConfig (K from the adapter: MuZero expands all 49 actions)."""
    s = cfg.search
    return SearchSettings(num_simulations=s.num_simulations, num_samples=adapter.num_children(s.num_samples),
                          discount=cfg.targets.discount, pb_c_init=s.pb_c_init, pb_c_base=s.pb_c_base,
                          root_dirichlet_alpha=s.dirichlet_alpha, root_exploration_fraction=s.exploration_fraction,
                          normalization=s.normalization, unvisited_value=s.unvisited_value,
                          root_selection=s.root_selection, max_considered=s.max_considered, value_scale=s.value_scale)
