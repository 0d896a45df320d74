"""Batched pUCT tree search shared by EMTS and every baseline (MuZero, Sampled MuZero, ...).

Modelled on DeepMind's mctx: the search is a pure function of (root output, recurrent
function, settings, rng) over fixed-size batched arrays; it imports no network, no
environment and no torch. The tree bookkeeping (selection, expansion, backup) is one numba
kernel call per simulation over the whole batch; the only Python per simulation is one
batched ``recurrent_fn`` call.

Public API (shapes: B roots, K children per node, A action width, E embedding shape)::

    RootOutput(prior_logits [B,K], value [B], embedding [B,*E] float32,
               actions [B,K,A] float32, valid [B,K] bool | None)
    RecurrentOutput(reward [B], discount [B] (0 = terminal, 1 = continue),
                    prior_logits [B,K], value [B], actions [B,K,A] float32, valid [B,K] | None)
    recurrent_fn(params, rng, action [B,A] float32, embedding [B,*E] float32)
        -> (RecurrentOutput, new_embedding [B,*E])
    SearchSettings(num_simulations=100, num_samples=20, discount=0.997, pb_c_init=1.25,
                   pb_c_base=19652, root_dirichlet_alpha=0.3, root_exploration_fraction=0.25,
                   normalization="tree"|"node"|"none", value_bounds=None,
                   unvisited_value="zero"|"parent", max_depth=None,
                   root_selection="puct"|"gumbel", max_considered=16, gumbel_scale=1.0)
    search(root, recurrent_fn, settings, rng, params=None)
        -> SearchOutput(visit_counts [B,K], root_q [B,K], root_value [B],
                        children_actions [B,K,A], root_prior [B,K], root_valid [B,K], tree,
                        chosen [B] | None, improved_policy [B,K] | None)   (the last two: Gumbel root)
    select_action(output, temperature=0.0, rng=None) -> [B] child index (a Gumbel root's own choice)
    puct_scores(prior [K], visits [K], q_norm [K], valid [K], c1, c2) -> [K]

pUCT (paper + MuZero), N(s) = sum of the valid children's visits, P = softmax of the
prior logits over the valid children::

    Q_norm(s,a) + P(s,a) * sqrt(N(s)) / (1 + N(s,a)) * (c1 + log((N(s) + c2 + 1) / c2))

with ``Q(s,a) = r(s,a) + discount * continuation * value(child)``.

Helpers (numpy, batched, log space): ``masked_softmax``, ``add_dirichlet_noise``,
``sampled_muzero_prior``, ``emts_root_prior``, ``emts_root_sampling_log_density``,
``emts_root_sampling_mixture``, ``fused_expert_log_density``, ``visit_count_target``,
``emts_posterior_target``.

A discrete MuZero search over all actions is the special case K = number of actions with
the fixed actions (indices stored as floats, A = 1) at every node and prior = the logits.
"""

from __future__ import annotations

import numpy as np

from emts.search import kernels as _kernels
from emts.search.priors import (
    add_dirichlet_noise,
    emts_posterior_target,
    emts_root_prior,
    emts_root_sampling_log_density,
    emts_root_sampling_mixture,
    fused_expert_log_density,
    masked_softmax,
    sampled_muzero_prior,
    visit_count_target,
)
from emts.search.search import RecurrentFn, search, select_action
from emts.search.types import RecurrentOutput, RootOutput, SearchOutput, SearchSettings, Tree


def puct_scores(prior, visits, q_norm, valid=None, c1: float = 1.25, c2: float = 19652.0) -> np.ndarray:
    """pUCT of one node's K children (the kernel's formula): ``[K]`` float64, -inf = invalid.

    ``prior`` normalised probabilities, ``visits`` child visit counts, ``q_norm`` the
    already normalised Q (unvisited filled as the search does).
    """
    prior = np.ascontiguousarray(prior, dtype=np.float64)
    k = prior.shape[0]
    valid = np.ones(k, dtype=np.bool_) if valid is None else np.ascontiguousarray(valid, dtype=np.bool_)
    out = np.empty(k, dtype=np.float64)
    _kernels.node_puct_scores(prior, np.ascontiguousarray(visits, dtype=np.int32),
                              np.ascontiguousarray(q_norm, dtype=np.float64), valid, float(c1), float(c2), out)
    return out


__all__ = [
    "RecurrentFn", "RecurrentOutput", "RootOutput", "SearchOutput", "SearchSettings", "Tree",
    "add_dirichlet_noise", "emts_posterior_target", "emts_root_prior", "emts_root_sampling_log_density",
    "emts_root_sampling_mixture", "fused_expert_log_density", "masked_softmax", "puct_scores",
    "sampled_muzero_prior", "search", "select_action", "visit_count_target",
]
