"""``search`` and ``select_action``: the batched pUCT tree search as a pure function.

``search(root, recurrent_fn, settings, rng, params)`` allocates a ``Tree`` of
``N = num_simulations + 1`` node slots per root, writes the roots, then runs S simulations.
Each simulation is one numba kernel call over the whole batch (expansion + backup of the
previous simulation, selection of the next) and one batched ``recurrent_fn`` call::

    recurrent_fn(params, rng, action [B, A] float32, embedding [B, *E] float32)
        -> (RecurrentOutput, new_embedding [B, *E])

The inputs are the action of the child being expanded and the embedding of its parent;
for roots whose simulation ended at a terminal node or at ``max_depth`` nothing is expanded
and that row of the output is ignored. The input arrays are fresh for every call.
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np

from emts.search import gumbel as gumbel_root
from emts.search import kernels
from emts.search.priors import add_dirichlet_noise, masked_softmax
from emts.search.types import RecurrentOutput, RootOutput, SearchOutput, SearchSettings, Tree

RecurrentFn = Callable[[Any, np.random.Generator, np.ndarray, np.ndarray], tuple[RecurrentOutput, np.ndarray]]

_NORM = {"tree": kernels.NORM_TREE, "node": kernels.NORM_NODE, "none": kernels.NORM_NONE}
_FILL = {"zero": kernels.FILL_ZERO, "parent": kernels.FILL_PARENT}


def _valid_or_ones(valid: np.ndarray | None, shape: tuple[int, ...]) -> np.ndarray:
    if valid is None:
        return np.ones(shape, dtype=np.bool_)
    v = np.ascontiguousarray(valid, dtype=np.bool_)
    if v.shape != shape:
        raise ValueError(f"valid has shape {v.shape}, expected {shape}")
    return v


def _empty_tree(batch: int, n_nodes: int, k: int, a_dim: int, d: int, value_bounds) -> Tree:
    lo, hi = (np.inf, -np.inf) if value_bounds is None else (float(value_bounds[0]), float(value_bounds[1]))
    min_max = np.empty((batch, 2), dtype=np.float64)
    min_max[:, 0] = lo
    min_max[:, 1] = hi
    return Tree(
        node_visits=np.zeros((batch, n_nodes), dtype=np.int32),
        node_values=np.zeros((batch, n_nodes), dtype=np.float64),
        node_raw_values=np.zeros((batch, n_nodes), dtype=np.float64),
        node_parents=np.full((batch, n_nodes), -1, dtype=np.int32),
        node_actions=np.full((batch, n_nodes), -1, dtype=np.int32),
        node_depth=np.zeros((batch, n_nodes), dtype=np.int32),
        node_terminal=np.zeros((batch, n_nodes), dtype=np.bool_),
        children_index=np.full((batch, n_nodes, k), -1, dtype=np.int32),
        children_prior=np.zeros((batch, n_nodes, k), dtype=np.float64),
        children_valid=np.zeros((batch, n_nodes, k), dtype=np.bool_),
        children_visits=np.zeros((batch, n_nodes, k), dtype=np.int32),
        children_rewards=np.zeros((batch, n_nodes, k), dtype=np.float64),
        children_discounts=np.zeros((batch, n_nodes, k), dtype=np.float64),
        children_values=np.zeros((batch, n_nodes, k), dtype=np.float64),
        children_actions=np.zeros((batch, n_nodes, k, a_dim), dtype=np.float32),
        embeddings=np.zeros((batch, n_nodes, d), dtype=np.float32),
        min_max=min_max,
        num_nodes=np.zeros(batch, dtype=np.int32),
    )


def _check_recurrent(out: RecurrentOutput, emb: np.ndarray, batch: int, k: int, a_dim: int, d: int):
    reward = np.ascontiguousarray(out.reward, dtype=np.float64).reshape(batch)
    discount = np.ascontiguousarray(out.discount, dtype=np.float64).reshape(batch)
    logits = np.ascontiguousarray(out.prior_logits, dtype=np.float64)
    value = np.ascontiguousarray(out.value, dtype=np.float64).reshape(batch)
    actions = np.ascontiguousarray(out.actions, dtype=np.float32)
    if logits.shape != (batch, k):
        raise ValueError(f"recurrent prior_logits has shape {logits.shape}, expected {(batch, k)}")
    if actions.shape != (batch, k, a_dim):
        raise ValueError(f"recurrent actions has shape {actions.shape}, expected {(batch, k, a_dim)}")
    valid = _valid_or_ones(out.valid, (batch, k))
    new_emb = np.ascontiguousarray(emb, dtype=np.float32).reshape(batch, -1)
    if new_emb.shape[1] != d:
        raise ValueError(f"recurrent embedding has {new_emb.shape[1]} values per root, expected {d}")
    return reward, discount, logits, value, actions, valid, new_emb


def search(
    root: RootOutput,
    recurrent_fn: RecurrentFn,
    settings: SearchSettings,
    rng: np.random.Generator,
    params: Any = None,
) -> SearchOutput:
    """Run ``settings.num_simulations`` simulations from each of the B roots (pUCT below the
    root; at the root pUCT or, with ``settings.root_selection == "gumbel"``, Gumbel MuZero's
    sequential halving, see ``emts.search.gumbel``).

    ``root.prior_logits`` are softmax-normalised over the valid children (pass e.g.
    ``log P_adj`` from ``emts_root_prior`` for EMTS, or ``sampled_muzero_prior`` logits);
    Dirichlet noise is then mixed in if ``settings.root_exploration_fraction > 0``. ``rng``
    drives the noise and is handed to ``recurrent_fn`` (same seed -> same output).
    """
    logits = np.asarray(root.prior_logits, dtype=np.float64)
    if logits.ndim != 2:
        raise ValueError(f"root prior_logits must be [B, K], got shape {logits.shape}")
    batch, k = logits.shape
    if k != settings.num_samples:
        raise ValueError(f"root has {k} children but settings.num_samples is {settings.num_samples}")
    actions = np.ascontiguousarray(root.actions, dtype=np.float32)
    if actions.ndim != 3 or actions.shape[:2] != (batch, k):
        raise ValueError(f"root actions must be [B, K, A] = [{batch}, {k}, A], got shape {actions.shape}")
    a_dim = actions.shape[2]
    value = np.ascontiguousarray(root.value, dtype=np.float64).reshape(batch)
    emb = np.ascontiguousarray(root.embedding, dtype=np.float32)
    emb_shape = emb.shape[1:]
    emb2 = emb.reshape(batch, -1)
    d = emb2.shape[1]
    valid = _valid_or_ones(root.valid, (batch, k))

    prior = masked_softmax(logits, valid)
    use_gumbel = settings.root_selection == "gumbel"
    if use_gumbel:  # the Gumbel noise is the root's exploration: no Dirichlet noise on top
        with np.errstate(divide="ignore"):
            log_prior = np.where(valid, np.log(prior), -np.inf)
        noise = rng.gumbel(size=(batch, k)) * float(settings.gumbel_scale) if settings.gumbel_scale > 0 else np.zeros((batch, k))
        noise = np.where(valid, noise, 0.0)
    elif settings.root_exploration_fraction > 0.0:
        prior = add_dirichlet_noise(prior, rng, settings.root_dirichlet_alpha, settings.root_exploration_fraction, valid)
    prior = np.ascontiguousarray(prior, dtype=np.float64)

    s_count = int(settings.num_simulations)
    n_nodes = s_count + 1
    tree = _empty_tree(batch, n_nodes, k, a_dim, d, settings.value_bounds)
    kernels.init_root_kernel(prior, valid, actions, value, emb2, tree.node_visits, tree.node_values,
                             tree.node_raw_values, tree.node_parents, tree.node_actions, tree.node_depth,
                             tree.children_prior, tree.children_valid, tree.children_actions, tree.embeddings,
                             tree.num_nodes)

    sel_parent = np.zeros(batch, dtype=np.int32)
    sel_action = np.zeros(batch, dtype=np.int32)
    sel_expand = np.zeros(batch, dtype=np.bool_)
    sel_leaf = np.zeros(batch, dtype=np.int32)
    root_force = np.full(batch, -1, dtype=np.int32)
    # placeholders for the first call (no backup yet)
    out = (np.zeros(batch), np.ones(batch), np.zeros((batch, k)), np.zeros(batch),
           np.zeros((batch, k, a_dim), dtype=np.float32), np.ones((batch, k), dtype=np.bool_),
           np.zeros((batch, d), dtype=np.float32))
    consts = (float(settings.discount), float(settings.pb_c_init), float(settings.pb_c_base),
              _NORM[settings.normalization], _FILL[settings.unvisited_value],
              int(settings.max_depth) if settings.max_depth is not None else n_nodes + 1)

    def sigma_q() -> np.ndarray:  # [B, K] Gumbel's transformed completed Q of the root children
        return gumbel_root.completed_q(_root_q(tree), tree.children_visits[:, 0, :], prior, valid,
                                       tree.node_raw_values[:, 0], float(settings.value_scale))

    for sim in range(s_count + 1):
        in_action = np.empty((batch, a_dim), dtype=np.float32)
        in_emb = np.empty((batch, d), dtype=np.float32)
        if use_gumbel:  # back up first: the next root child depends on the Q values it brings
            if sim > 0:
                kernels.step_kernel(*tree, sel_parent, sel_action, sel_expand, sel_leaf, root_force, *out,
                                    in_action, in_emb, True, False, *consts)
            if sim < s_count:
                root_force[:] = gumbel_root.root_child(sim, s_count, int(settings.max_considered), noise, log_prior,
                                                       sigma_q(), tree.children_visits[:, 0, :], valid)
                kernels.step_kernel(*tree, sel_parent, sel_action, sel_expand, sel_leaf, root_force, *out,
                                    in_action, in_emb, False, True, *consts)
        else:
            kernels.step_kernel(*tree, sel_parent, sel_action, sel_expand, sel_leaf, root_force, *out,
                                in_action, in_emb, sim > 0, sim < s_count, *consts)
        if sim == s_count:
            break
        rec, new_emb = recurrent_fn(params, rng, in_action, in_emb.reshape((batch,) + emb_shape))
        out = _check_recurrent(rec, new_emb, batch, k, a_dim, d)

    visits = tree.children_visits[:, 0, :].copy()
    root_q = np.where(visits > 0, _root_q(tree), 0.0)
    chosen = improved = None
    if use_gumbel:
        sq = sigma_q()
        chosen = gumbel_root.final_choice(noise, log_prior, sq, visits, valid)
        improved = gumbel_root.improved_policy(log_prior, sq, valid)
    return SearchOutput(
        visit_counts=visits,
        root_q=root_q,
        root_value=tree.node_values[:, 0].copy(),
        children_actions=tree.children_actions[:, 0].copy(),
        root_prior=prior,
        root_valid=valid,
        tree=tree,
        chosen=chosen,
        improved_policy=improved,
    )


def _root_q(tree: Tree) -> np.ndarray:
    """Edge Q [B, K] of the root children (meaningful where visited)."""
    return tree.children_rewards[:, 0, :] + tree.children_discounts[:, 0, :] * tree.children_values[:, 0, :]


def select_action(output: SearchOutput, temperature: float = 0.0, rng: np.random.Generator | None = None) -> np.ndarray:
    """Child index per root ([B] int64) from the root visit counts.

    A Gumbel search has already chosen (``output.chosen``: its Gumbel noise is the exploration,
    so ``temperature`` is ignored).

    ``temperature == 0``: the most visited child; ties go to the higher Q, then to the lower
    index. ``temperature > 0``: sample with probability ``N^(1/T) / sum N^(1/T)`` (needs
    ``rng``). A root whose children are all unvisited falls back to its prior.
    """
    if output.chosen is not None:
        return np.asarray(output.chosen, dtype=np.int64)
    visits = np.asarray(output.visit_counts)
    valid = np.asarray(output.root_valid, dtype=bool)
    counts = np.where(valid, visits, -1)
    if temperature == 0.0:
        best = counts == counts.max(axis=1, keepdims=True)
        q = np.where(best, output.root_q, -np.inf)
        return np.argmax(q == q.max(axis=1, keepdims=True), axis=1)
    if temperature < 0.0:
        raise ValueError(f"temperature must be >= 0, got {temperature}")
    if rng is None:
        raise ValueError("select_action with temperature > 0 needs an rng")
    with np.errstate(divide="ignore"):
        logp = np.where(valid & (visits > 0), np.log(np.maximum(visits, 1)) / temperature, -np.inf)
        no_visit = ~np.isfinite(logp).any(axis=1)
        if no_visit.any():
            logp[no_visit] = np.where(valid[no_visit], np.log(output.root_prior[no_visit]), -np.inf)
    logp = logp - logp.max(axis=1, keepdims=True)
    p = np.exp(logp)
    p /= p.sum(axis=1, keepdims=True)
    cdf = np.cumsum(p, axis=1)
    u = rng.random(p.shape[0])[:, None] * cdf[:, -1:]
    idx = (cdf <= u).sum(axis=1)
    return np.minimum(idx, p.shape[1] - 1)
