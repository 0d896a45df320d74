"""Numba kernels of the batched tree search: selection, expansion and backup over the batch.

One call of ``step_kernel`` per simulation does, for every root ``b`` of the batch, the
expansion + backup of the previous simulation (from the recurrent output) and then the
selection of the next one (writing the recurrent function's inputs). All arrays are the
fields of ``emts.search.types.Tree`` (see there for shapes); dtypes are fixed by
``emts.search.search`` so each kernel compiles exactly once (``cache=True``).

pUCT of child ``a`` of node ``s`` (MuZero, paper eq. for the search)::

    N(s)   = sum_b N(s, b)                      (valid children only)
    score  = Q_norm(s, a) + P(s, a) * sqrt(N(s)) / (1 + N(s, a))
                                    * (c1 + log((N(s) + c2 + 1) / c2))

Ties (e.g. all children unvisited while N(s) = 0) go to the higher prior, then the lower
index, so the search is deterministic.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

NORM_TREE = 0
NORM_NODE = 1
NORM_NONE = 2
FILL_ZERO = 0
FILL_PARENT = 1
NORM_EPS = 1e-8


@njit(cache=True, inline="always")
def _puct_one(prior, child_visits, q_norm, sqrt_parent, c_term):
    """pUCT of one child given sqrt(N(s)) and c1 + log((N(s) + c2 + 1) / c2)."""
    return q_norm + prior * sqrt_parent / (1.0 + child_visits) * c_term


@njit(cache=True, inline="always")
def _normalize(q, lo, hi, mode):
    if mode == NORM_NONE:
        return q
    if hi < lo:  # no statistics yet
        return 0.0
    x = (q - lo) / max(hi - lo, NORM_EPS)
    return min(max(x, 0.0), 1.0)


@njit(cache=True)
def node_puct_scores(prior, child_visits, q_norm, valid, c1, c2, out):
    """pUCT of the K children of one node, written to ``out`` ([K] float64; -inf = invalid).

    prior [K] float64 (normalised), child_visits [K] int, q_norm [K] float64 (already
    normalised, unvisited filled), valid [K] bool. The kernel uses the same ``_puct_one``.
    """
    k_count = prior.shape[0]
    ns = 0
    for a in range(k_count):
        if valid[a]:
            ns += child_visits[a]
    sqrt_parent = math.sqrt(ns)
    c_term = c1 + math.log((ns + c2 + 1.0) / c2)
    for a in range(k_count):
        if valid[a]:
            out[a] = _puct_one(prior[a], child_visits[a], q_norm[a], sqrt_parent, c_term)
        else:
            out[a] = -np.inf


@njit(cache=True)
def _select_child(b, node, children_prior, children_valid, children_visits, children_rewards,
                  children_discounts, children_values, node_values, min_max, c1, c2, norm_mode, fill_mode):
    """Index of the pUCT-best child of ``node`` in root ``b``; -1 if it has no valid child."""
    k_count = children_prior.shape[2]
    ns = 0
    for a in range(k_count):
        if children_valid[b, node, a]:
            ns += children_visits[b, node, a]
    if norm_mode == NORM_NODE:
        lo = node_values[b, node]
        hi = lo
        for a in range(k_count):
            if children_valid[b, node, a] and children_visits[b, node, a] > 0:
                q = children_rewards[b, node, a] + children_discounts[b, node, a] * children_values[b, node, a]
                lo = min(lo, q)
                hi = max(hi, q)
    else:
        lo = min_max[b, 0]
        hi = min_max[b, 1]
    if fill_mode == FILL_PARENT:
        fill = _normalize(node_values[b, node], lo, hi, norm_mode)
    else:
        fill = 0.0
    sqrt_parent = math.sqrt(ns)
    c_term = c1 + math.log((ns + c2 + 1.0) / c2)
    best = -1
    best_score = -np.inf
    best_prior = -1.0
    for a in range(k_count):
        if not children_valid[b, node, a]:
            continue
        n = children_visits[b, node, a]
        if n > 0:
            q = children_rewards[b, node, a] + children_discounts[b, node, a] * children_values[b, node, a]
            qn = _normalize(q, lo, hi, norm_mode)
        else:
            qn = fill
        p = children_prior[b, node, a]
        s = _puct_one(p, n, qn, sqrt_parent, c_term)
        if best < 0 or s > best_score or (s == best_score and p > best_prior):
            best = a
            best_score = s
            best_prior = p
    return best


@njit(cache=True)
def _set_children(b, node, logits, valid, actions, children_prior, children_valid, children_actions):
    """Masked softmax of one node's K logits into its children's priors; copy actions."""
    k_count = logits.shape[0]
    m = -np.inf
    for a in range(k_count):
        if valid[a] and logits[a] > m:
            m = logits[a]
    total = 0.0
    n_valid = 0
    for a in range(k_count):
        children_valid[b, node, a] = valid[a]
        if valid[a]:
            n_valid += 1
            if m > -np.inf:
                e = math.exp(logits[a] - m)
            else:
                e = 0.0
            children_prior[b, node, a] = e
            total += e
        else:
            children_prior[b, node, a] = 0.0
        for d in range(actions.shape[1]):
            children_actions[b, node, a, d] = actions[a, d]
    for a in range(k_count):
        if valid[a]:
            if total > 0.0:
                children_prior[b, node, a] /= total
            else:  # every valid logit is -inf: uniform over the valid children
                children_prior[b, node, a] = 1.0 / n_valid


@njit(cache=True)
def step_kernel(
    # tree (emts.search.types.Tree fields, modified in place)
    node_visits, node_values, node_raw_values, node_parents, node_actions, node_depth, node_terminal,
    children_index, children_prior, children_valid, children_visits, children_rewards,
    children_discounts, children_values, children_actions, embeddings, min_max, num_nodes,
    # previous selection (read if do_backup, written if do_select)
    sel_parent,  # [B] int32: node whose child is expanded (or the leaf's parent)
    sel_action,  # [B] int32: child index expanded
    sel_expand,  # [B] bool: a new node is created from the recurrent output
    sel_leaf,  # [B] int32: leaf re-evaluated without expansion (terminal / max depth)
    root_force,  # [B] int32: root child the next simulation must take (Gumbel root), -1 = pUCT
    # recurrent output of the previous selection (read if do_backup)
    out_reward,  # [B] float64
    out_discount,  # [B] float64
    out_logits,  # [B, K] float64
    out_value,  # [B] float64
    out_actions,  # [B, K, A] float32
    out_valid,  # [B, K] bool
    out_emb,  # [B, D] float32
    # recurrent input of the next selection (written if do_select)
    in_action,  # [B, A] float32
    in_emb,  # [B, D] float32
    # settings
    do_backup, do_select, discount, c1, c2, norm_mode, fill_mode, max_depth,
):
    batch = node_visits.shape[0]
    a_dim = children_actions.shape[3]
    for b in range(batch):
        if do_backup:
            # ---- expansion -------------------------------------------------------------
            if sel_expand[b]:
                p = sel_parent[b]
                a = sel_action[b]
                c = num_nodes[b]
                num_nodes[b] = c + 1
                children_index[b, p, a] = c
                node_parents[b, c] = p
                node_actions[b, c] = a
                node_depth[b, c] = node_depth[b, p] + 1
                terminal = out_discount[b] == 0.0
                node_terminal[b, c] = terminal
                children_rewards[b, p, a] = out_reward[b]
                children_discounts[b, p, a] = discount * out_discount[b]
                leaf_value = 0.0 if terminal else out_value[b]
                node_raw_values[b, c] = leaf_value
                _set_children(b, c, out_logits[b], out_valid[b], out_actions[b],
                              children_prior, children_valid, children_actions)
                for d in range(embeddings.shape[2]):
                    embeddings[b, c, d] = out_emb[b, d]
                leaf = c
            else:
                leaf = sel_leaf[b]
                leaf_value = 0.0 if node_terminal[b, leaf] else node_raw_values[b, leaf]
            # ---- backup ----------------------------------------------------------------
            n = node_visits[b, leaf]
            node_values[b, leaf] = (node_values[b, leaf] * n + leaf_value) / (n + 1)
            node_visits[b, leaf] = n + 1
            g = leaf_value
            child = leaf
            while child != 0:
                p = node_parents[b, child]
                a = node_actions[b, child]
                children_visits[b, p, a] = node_visits[b, child]
                children_values[b, p, a] = node_values[b, child]
                r = children_rewards[b, p, a]
                dc = children_discounts[b, p, a]
                q = r + dc * node_values[b, child]
                if q < min_max[b, 0]:
                    min_max[b, 0] = q
                if q > min_max[b, 1]:
                    min_max[b, 1] = q
                g = r + dc * g
                n = node_visits[b, p]
                node_values[b, p] = (node_values[b, p] * n + g) / (n + 1)
                node_visits[b, p] = n + 1
                child = p
        if do_select:
            # ---- selection -------------------------------------------------------------
            node = 0
            depth = 0
            expand = False
            leaf = 0
            parent = 0
            action = 0
            while True:
                if node == 0 and root_force[b] >= 0:
                    a = root_force[b]
                else:
                    a = _select_child(b, node, children_prior, children_valid, children_visits, children_rewards,
                                      children_discounts, children_values, node_values, min_max, c1, c2,
                                      norm_mode, fill_mode)
                if a < 0:  # no valid child: re-evaluate the node itself
                    leaf = node
                    break
                child = children_index[b, node, a]
                if child < 0:
                    expand = True
                    parent = node
                    action = a
                    break
                node = child
                depth += 1
                if node_terminal[b, node] or depth >= max_depth:
                    leaf = node
                    break
            sel_expand[b] = expand
            sel_leaf[b] = leaf
            sel_parent[b] = parent
            sel_action[b] = action
            if expand:
                for d in range(a_dim):
                    in_action[b, d] = children_actions[b, parent, action, d]
                for d in range(embeddings.shape[2]):
                    in_emb[b, d] = embeddings[b, parent, d]
            else:  # the output is discarded; feed a harmless input
                for d in range(a_dim):
                    in_action[b, d] = 0.0
                for d in range(embeddings.shape[2]):
                    in_emb[b, d] = embeddings[b, leaf, d]


@njit(cache=True)
def init_root_kernel(root_prior, root_valid, root_actions, root_value, root_emb,
                     node_visits, node_values, node_raw_values, node_parents, node_actions, node_depth,
                     children_prior, children_valid, children_actions, embeddings, num_nodes):
    """Write the B roots (already normalised priors) into slot 0 of an empty tree."""
    batch = root_prior.shape[0]
    for b in range(batch):
        node_visits[b, 0] = 1
        node_values[b, 0] = root_value[b]
        node_raw_values[b, 0] = root_value[b]
        node_parents[b, 0] = -1
        node_actions[b, 0] = -1
        node_depth[b, 0] = 0
        for a in range(root_prior.shape[1]):
            children_prior[b, 0, a] = root_prior[b, a]
            children_valid[b, 0, a] = root_valid[b, a]
            for d in range(root_actions.shape[2]):
                children_actions[b, 0, a, d] = root_actions[b, a, d]
        for d in range(root_emb.shape[1]):
            embeddings[b, 0, d] = root_emb[b, d]
        num_nodes[b] = 1
