"""Training targets from replay: n-step values, rewards, policy targets, J-step unroll batches.

Conventions (one index = one decision of a trajectory of length L, discount gamma per decision):

* reward target of unroll step j: the summed skill reward ``u_{t+j}`` of decision ``t+j``;
* value target at position p: ``sum_{i<n} gamma^i u_{p+i} + gamma^n v_{p+n}``, where ``v`` is the
  stored root search value; when ``p + n`` reaches the trajectory end ``L`` the tail is
  ``gamma^(L-p) * v_after`` with ``v_after = 0`` for a terminal end and the stored bootstrap
  value otherwise (a cut episode);
* past the end of a terminal trajectory the state is absorbing: reward 0, value 0 (trained),
  no policy target; past a non-terminal end nothing is trained.
* policy target: the paper's posterior ``pi(z_k|s) ∝ p_ME(z_k|o)^(1/lambda) w(z_k|s)`` over
  the K stored children (``emts_posterior_target``), or MuZero's visit distribution.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from emts.observation import Observation, from_replay
from emts.search import emts_posterior_target, visit_count_target
from emts.training.replay import ReplayBuffer


def nstep_value_targets(rewards: np.ndarray, root_values: np.ndarray, terminal: bool, bootstrap_value: float,
                        discount: float, n: int) -> np.ndarray:
    """Value targets [L] of one trajectory (reference implementation, loops; see the module docstring)."""
    rewards = np.asarray(rewards, np.float64)
    root_values = np.asarray(root_values, np.float64)
    length = len(rewards)
    after = 0.0 if terminal else float(bootstrap_value)
    out = np.zeros(length)
    for p in range(length):
        z = 0.0
        for i in range(n):
            if p + i >= length:
                break
            z += discount ** i * rewards[p + i]
        z += discount ** n * root_values[p + n] if p + n < length else discount ** (length - p) * after
        out[p] = z
    return out


class UnrollBatch(NamedTuple):
    """B unrolls of J steps starting at sampled decisions t (numpy; the learner converts)."""

    obs: Observation  # observation at t: image [B, C, H, W] uint8 and the inputs the replay stores
    actions: np.ndarray  # [B, J, A] float32: action of decision t+j (the last real one repeated past the end)
    rewards: np.ndarray  # [B, J] float32: reward target of unroll step j
    reward_mask: np.ndarray  # [B, J] float32
    values: np.ndarray  # [B, J+1] float32: value target at t+j
    value_mask: np.ndarray  # [B, J+1] float32
    children: np.ndarray  # [B, J+1, K, A] float32: stored root children at t+j
    policy: np.ndarray  # [B, J+1, K] float32: policy target over the children
    policy_mask: np.ndarray  # [B, J+1] float32
    expert_latents: np.ndarray | None  # [B, J+1, N, d] float32 (EMTS)
    positions: np.ndarray  # [B] int64: flat replay index of t (for debugging / priorities)
    # only for the consistency loss: the observations actually seen after each unroll action
    next_obs: Observation | None = None  # at t+1..t+J: image [B, J, C, H, W] (the last real one past the end)
    next_obs_mask: np.ndarray | None = None  # [B, J] float32: 1 where t+j lies inside the trajectory


def _value_targets(buf: ReplayBuffer, pos: np.ndarray, end: np.ndarray, terminal: np.ndarray, boot: np.ndarray,
                   discount: float, n: int, value_field: str = "root_value") -> tuple[np.ndarray, np.ndarray]:
    """Vectorised n-step targets at flat positions ``pos`` [...] of trajectories ending at ``end``
    [...] (positions may lie past the end: absorbing, see the module docstring) -> (targets, mask)."""
    d = buf.data
    cap = buf.capacity
    offs = np.arange(n)
    idx = pos[..., None] + offs  # [..., n]
    inside = idx < end[..., None]
    r = np.where(inside, d["reward"][np.minimum(idx, cap - 1)], 0.0)
    z = (r * discount ** offs).sum(-1)
    boot_idx = pos + n
    has_boot = boot_idx < end
    tail_value = np.where(has_boot, d[value_field][np.minimum(boot_idx, cap - 1)], np.where(terminal, 0.0, boot))
    tail_power = np.where(has_boot, n, np.maximum(end - pos, 0))
    z = z + discount ** tail_power * tail_value
    past = pos >= end
    z = np.where(past, 0.0, z)
    mask = np.where(past, terminal.astype(np.float64), 1.0)
    return z.astype(np.float32), mask.astype(np.float32)


def policy_targets(visits: np.ndarray, valid: np.ndarray, log_p_me: np.ndarray | None, kind: str, lam: float,
                   visit_weight: str) -> np.ndarray:
    """Policy targets [..., K] from visit counts [..., K] (and log p_ME [..., K] for the posterior).

    ``kind="posterior"`` (paper eq. 7) with ``visit_weight``: ``"exp"`` = ``exp(N)`` (eq. 8,
    literal), ``"exp_normalized"`` = ``exp(N / sum N)``, ``"linear"`` = ``N / sum N``;
    ``kind="visits"``: MuZero's ``N / sum N`` (also the fallback without experts).
    """
    shape = visits.shape
    k = shape[-1]
    n = visits.reshape(-1, k).astype(np.float64)
    v = valid.reshape(-1, k)
    if kind == "visits" or log_p_me is None:
        return visit_count_target(n, v).reshape(shape).astype(np.float32)
    lp = log_p_me.reshape(-1, k).astype(np.float64)
    if visit_weight == "exp_normalized":
        tot = np.maximum(np.where(v, n, 0.0).sum(-1, keepdims=True), 1.0)
        out = emts_posterior_target(n / tot, lp, lam, "exp", v)
    else:
        out = emts_posterior_target(n, lp, lam, visit_weight, v)
    return out.reshape(shape).astype(np.float32)


def make_unroll_batch(buf: ReplayBuffer, pos: np.ndarray, unroll: int, discount: float, td_steps: int,
                      policy_kind: str = "visits", lam: float = 1.0, visit_weight: str = "exp",
                      next_obs: bool = False) -> UnrollBatch:
    """Targets for unrolls of ``unroll`` steps starting at flat replay positions ``pos`` [B]
    (``next_obs``: also the observations at t+1..t+J, for the consistency loss)."""
    d = buf.data
    pos = np.asarray(pos, np.int64)
    end = d["traj_end"][pos]  # [B]
    terminal = d["traj_terminal"][pos]
    boot = d["traj_bootstrap"][pos].astype(np.float64)
    j = np.arange(unroll + 1)
    at = pos[:, None] + j  # [B, J+1]
    inside = at < end[:, None]
    last = end - 1
    clipped = np.minimum(at, last[:, None])  # index of the data used at each step (last real past the end)

    values, value_mask = _value_targets(buf, at, np.broadcast_to(end[:, None], at.shape),
                                        np.broadcast_to(terminal[:, None], at.shape),
                                        np.broadcast_to(boot[:, None], at.shape), discount, td_steps)
    step = clipped[:, :unroll]
    step_inside = inside[:, :unroll]
    rewards = np.where(step_inside, d["reward"][step], 0.0).astype(np.float32)
    reward_mask = np.where(step_inside, 1.0, terminal[:, None].astype(np.float64)).astype(np.float32)
    lp = d["log_p_me"][clipped] if "log_p_me" in d else None
    if "improved_policy" in d:  # a Gumbel root: its improved policy takes the place of the visit shares
        policy = policy_targets(d["improved_policy"][clipped], d["valid"][clipped], lp, policy_kind, lam, "linear")
    else:
        policy = policy_targets(d["visits"][clipped], d["valid"][clipped], lp, policy_kind, lam, visit_weight)
    return UnrollBatch(
        obs=from_replay(d, pos),
        actions=d["action"][step],
        rewards=rewards,
        reward_mask=reward_mask,
        values=values,
        value_mask=value_mask,
        children=d["children"][clipped],
        policy=policy,
        policy_mask=inside.astype(np.float32),
        expert_latents=d["expert_latents"][clipped] if "expert_latents" in d else None,
        positions=pos,
        next_obs=from_replay(d, clipped[:, 1:]) if next_obs else None,
        next_obs_mask=inside[:, 1:].astype(np.float32) if next_obs else None,
    )
