"""Tests of emts.search: pUCT, normalisation, backup, priors, targets, determinism, bench."""

from __future__ import annotations

import argparse
import io
import json
import math
from contextlib import redirect_stdout

import numpy as np
import pytest

from emts.search import (
    RecurrentOutput,
    RootOutput,
    SearchSettings,
    add_dirichlet_noise,
    emts_posterior_target,
    emts_root_prior,
    emts_root_sampling_log_density,
    emts_root_sampling_mixture,
    fused_expert_log_density,
    masked_softmax,
    puct_scores,
    sampled_muzero_prior,
    search,
    select_action,
    visit_count_target,
)
from emts.search import kernels

# ---------------------------------------------------------------------------------------------
# problems


def _index_actions(batch: int, k: int) -> np.ndarray:
    return np.tile(np.arange(k, dtype=np.float32)[None, :, None], (batch, 1, 1))


def bandit(rewards, prior_logits=None, batch: int = 1, terminal: bool = True, value: float = 0.0):
    """Depth-1 bandit: child a pays rewards[a]; children are terminal (or have a fixed value)."""
    rewards = np.asarray(rewards, dtype=np.float64)
    k = rewards.shape[0]
    logits = np.zeros((batch, k)) if prior_logits is None else np.broadcast_to(np.asarray(prior_logits, float), (batch, k))
    root = RootOutput(prior_logits=logits, value=np.zeros(batch), embedding=np.zeros((batch, 1), np.float32),
                      actions=_index_actions(batch, k))

    def fn(params, rng, action, emb):
        a = action[:, 0].astype(int)
        out = RecurrentOutput(reward=rewards[a], discount=np.full(batch, 0.0 if terminal else 1.0),
                              prior_logits=np.zeros((batch, k)), value=np.full(batch, value),
                              actions=_index_actions(batch, k))
        return out, emb

    return root, fn


def settings(k: int, sims: int, **kw) -> SearchSettings:
    kw.setdefault("root_exploration_fraction", 0.0)
    return SearchSettings(num_simulations=sims, num_samples=k, **kw)


RNG = np.random.default_rng

# ---------------------------------------------------------------------------------------------
# bandit behaviour


def test_bandit_best_child_gets_most_visits_and_share_grows():
    rewards = [0.1, 0.5, 0.9, 0.2, 0.3]
    root, fn = bandit(rewards, batch=2)
    shares = []
    for sims in (50, 400):
        out = search(root, fn, settings(5, sims), RNG(0))
        assert (np.argmax(out.visit_counts, axis=1) == 2).all()
        assert (out.visit_counts.sum(axis=1) == sims).all()
        np.testing.assert_allclose(out.root_q[0], rewards)  # terminal children: Q = reward
        shares.append(out.visit_counts[0, 2] / sims)
        assert (select_action(out) == 2).all()
    assert shares[1] > shares[0] + 0.1, shares


def test_visits_follow_priors_when_q_is_equal():
    prior = np.array([0.5, 0.25, 0.15, 0.1])
    sims = 400
    for rewards in ([0.0] * 4, [1.0] * 4):  # with min == max the normalised Q is 0 for every child
        root, fn = bandit(rewards, prior_logits=np.log(prior))
        out = search(root, fn, settings(4, sims), RNG(0))
        # equal Q: pUCT keeps (1 + N(s,a)) proportional to P(s,a)
        expected = prior * (sims + 4) - 1
        assert np.abs(out.visit_counts[0] - expected).max() <= 2, (out.visit_counts, expected)
    # changing only the priors changes the visits (priors reach pUCT)
    root2, fn2 = bandit([0.0] * 4, prior_logits=np.log(prior[::-1].copy()))
    out2 = search(root2, fn2, settings(4, sims), RNG(0))
    assert list(np.argsort(out2.visit_counts[0])) == [0, 1, 2, 3]


def test_emts_expert_boost_raises_visits_of_expert_child():
    k, j = 6, 4
    log_f = np.full((1, k), np.log(0.2))  # network indifferent (density 0.2 at every child)
    centers = np.arange(k, dtype=float)
    sigma = 0.2  # expert 0: Gaussian peaked at child j (density 2.0 there); expert 1 far away
    log_experts = np.stack([-0.5 * ((centers - j) / sigma) ** 2 - np.log(np.sqrt(2 * np.pi) * sigma),
                            np.full(k, -30.0)])[None]  # [1, N=2, K]
    visits = {}
    for gamma in (0.0, 0.5):
        root, fn = bandit([0.3] * k, prior_logits=emts_root_prior(log_f, log_experts, gamma))
        visits[gamma] = search(root, fn, settings(k, 60), RNG(0)).visit_counts[0]
    assert visits[0.0].tolist() == [10] * k
    assert visits[0.5][j] > 2 * visits[0.0][j], visits
    assert visits[0.5].sum() == visits[0.0].sum() == 60


def test_dirichlet_noise_reaches_the_search():
    root, fn = bandit([0.0] * 8)
    a = search(root, fn, settings(8, 100), RNG(0)).visit_counts[0]
    out = search(root, fn, settings(8, 100, root_exploration_fraction=0.5, root_dirichlet_alpha=0.3), RNG(0))
    assert np.isclose(out.root_prior.sum(), 1.0)
    assert not np.array_equal(a, out.visit_counts[0])


# ---------------------------------------------------------------------------------------------
# pUCT, normalisation


def test_puct_scores_hand_computed():
    prior = [0.5, 0.3, 0.2, 0.9]
    visits = [2, 1, 0, 7]
    q = [0.4, 0.8, 0.0, 1.0]
    valid = [True, True, True, False]
    # N(s) = 3 (the invalid child does not count); c = 1.25 + log(19656 / 19652)
    c = 1.25 + 0.000203531
    s3 = 1.7320508
    expected = [0.4 + 0.5 * s3 / 3 * c, 0.8 + 0.3 * s3 / 2 * c, 0.0 + 0.2 * s3 / 1 * c]
    got = puct_scores(prior, visits, q, valid, 1.25, 19652.0)
    np.testing.assert_allclose(got[:3], expected, rtol=1e-6)
    assert got[3] == -np.inf
    # N(s) = 0: only Q counts
    np.testing.assert_allclose(puct_scores([0.5, 0.5], [0, 0], [0.2, 0.1]), [0.2, 0.1])


def test_kernel_selection_agrees_with_puct_scores():
    rng = np.random.default_rng(3)
    k = 6
    rewards = rng.uniform(-1, 2, size=k)
    logits = rng.normal(size=k)
    root, fn = bandit(rewards, prior_logits=logits)
    for sims in range(3, 30, 4):
        out = search(root, fn, settings(k, sims), RNG(0))
        t = out.tree
        q = t.children_rewards[0, 0] + t.children_discounts[0, 0] * t.children_values[0, 0]
        lo, hi = t.min_max[0]
        qn = np.where(out.visit_counts[0] > 0, np.clip((q - lo) / max(hi - lo, 1e-8), 0, 1), 0.0)
        scores = puct_scores(out.root_prior[0], out.visit_counts[0], qn)
        nxt = search(root, fn, settings(k, sims + 1), RNG(0))
        chosen = int(np.argmax(nxt.visit_counts[0] - out.visit_counts[0]))
        best = np.flatnonzero(scores == scores.max())
        assert chosen == best[np.argmax(out.root_prior[0][best])], (sims, scores, chosen)


def test_normalize_formula():
    assert kernels._normalize(3.0, 2.0, 4.0, kernels.NORM_TREE) == 0.5
    assert kernels._normalize(5.0, 2.0, 4.0, kernels.NORM_TREE) == 1.0  # clipped
    assert kernels._normalize(3.0, np.inf, -np.inf, kernels.NORM_TREE) == 0.0  # no statistics
    assert kernels._normalize(2.0, 2.0, 2.0, kernels.NORM_TREE) == 0.0  # degenerate
    assert kernels._normalize(3.5, 2.0, 4.0, kernels.NORM_NONE) == 3.5


def test_min_max_trace_hand_computed():
    # terminal bandit, rewards 2, 4, 3, equal priors:
    # sim 1: N(s)=0, all scores 0 -> child 0 (tie: lowest index). stats [2, 2]
    # sim 2: child 0 normalised 0, explore 1/3*1/2*c < 1/3*1*c of the others -> child 1. stats [2, 4]
    # sim 3: child 1: 1 + 1/3*sqrt(2)/2*c = 1.29; child 2: 1/3*sqrt(2)*c = 0.59 -> child 1 again
    root, fn = bandit([2.0, 4.0, 3.0])
    out = search(root, fn, settings(3, 3), RNG(0))
    assert out.visit_counts[0].tolist() == [1, 2, 0]
    assert out.tree.min_max[0].tolist() == [2.0, 4.0]
    # with known bounds [0, 10] sim 3 scores child 1 at 0.4 + 0.29, child 2 at 0.59 -> still 1
    out = search(root, fn, settings(3, 3, value_bounds=(0.0, 10.0)), RNG(0))
    assert out.tree.min_max[0].tolist() == [0.0, 10.0]
    # with bounds [0, 100] child 1 scores 0.04 + 0.29 < 0.59 -> child 2
    out = search(root, fn, settings(3, 3, value_bounds=(0.0, 100.0)), RNG(0))
    assert out.visit_counts[0].tolist() == [1, 1, 1]


def test_unvisited_parent_fill_and_node_normalisation_find_best_child():
    root, fn = bandit([0.1, 0.5, 0.9, 0.2], terminal=False, value=0.0)
    for kw in ({"unvisited_value": "parent"}, {"normalization": "node"}, {"normalization": "none"}):
        out = search(root, fn, settings(4, 200, discount=0.5, **kw), RNG(0))
        assert np.argmax(out.visit_counts[0]) == 2, kw


# ---------------------------------------------------------------------------------------------
# backup, discount, terminal, depth


def chain(v_root=0.5):
    """K=1 chain: root -(r=1)-> s1 (value 2) -(r=3, terminal, value 100)-> s2."""
    root = RootOutput(prior_logits=np.zeros((1, 1)), value=np.array([v_root]),
                      embedding=np.zeros((1, 1), np.float32), actions=np.zeros((1, 1, 1), np.float32))

    def fn(params, rng, action, emb):
        depth = emb[:, 0]
        first = depth == 0
        out = RecurrentOutput(reward=np.where(first, 1.0, 3.0), discount=np.where(first, 1.0, 0.0),
                              prior_logits=np.zeros((1, 1)), value=np.where(first, 2.0, 100.0),
                              actions=np.zeros((1, 1, 1), np.float32))
        return out, emb + 1

    return root, fn


def test_backup_discount_and_terminal_hand_computed():
    root, fn = chain()
    g = 0.9
    # sim 1: expand s1: Q(root) = 1 + 0.9 * 2
    out = search(root, fn, settings(1, 1, discount=g), RNG(0))
    assert np.isclose(out.root_q[0, 0], 1 + g * 2)
    # sim 2: expand s2 (terminal: its value 100 is ignored, edge discount 0): Q(s1) = 3,
    # value(s1) = mean(2, 3) = 2.5, Q(root) = 1 + 0.9 * 2.5
    out = search(root, fn, settings(1, 2, discount=g), RNG(0))
    t = out.tree
    assert np.isclose(out.root_q[0, 0], 1 + g * 2.5)
    assert t.node_terminal[0].tolist() == [False, False, True]
    assert t.children_discounts[0, 1, 0] == 0.0 and t.children_rewards[0, 1, 0] == 3.0
    # sim 3: the terminal leaf is revisited, not expanded: value(s1) = mean(2, 3, 3)
    out = search(root, fn, settings(1, 3, discount=g), RNG(0))
    t = out.tree
    assert t.num_nodes[0] == 3
    assert t.node_visits[0, :3].tolist() == [4, 3, 2]
    np.testing.assert_allclose(t.node_values[0, 1], 8 / 3)
    np.testing.assert_allclose(out.root_q[0, 0], 1 + g * 8 / 3)
    # root: its own value, then returns 1 + 0.9*2, 1 + 0.9*3, 1 + 0.9*3
    np.testing.assert_allclose(out.root_value[0], (0.5 + 2.8 + 3.7 + 3.7) / 4)
    np.testing.assert_allclose(t.node_values[0, 2], 0.0)


def test_backup_two_level_tree_hand_computed():
    # root (v=0) with K=2 children, both non-terminal; rewards by action (a0: 1, a1: 0), value of
    # every new node 0.5, discount 1. Priors [0.9, 0.1] at every node.
    k = 2
    logits = np.log([[0.9, 0.1]])
    root = RootOutput(prior_logits=logits, value=np.zeros(1), embedding=np.zeros((1, 1), np.float32),
                      actions=_index_actions(1, k))

    def fn(params, rng, action, emb):
        a = action[:, 0]
        return RecurrentOutput(reward=np.where(a == 0, 1.0, 0.0), discount=np.ones(1), prior_logits=logits,
                               value=np.full(1, 0.5), actions=_index_actions(1, k)), emb

    out = search(root, fn, settings(k, 3, discount=1.0), RNG(0))
    t = out.tree
    # sim 1: N(s)=0 -> tie on Q, higher prior: child 0 (node 1). Q = 1.5; stats [1.5, 1.5]
    # sim 2: root: child 0 normalised 0 + 0.9*1/2*c, child 1 unvisited 0 + 0.1*1*c -> child 0,
    #        node 1 is a leaf with no visited children -> its child 0 (node 2): return
    #        1 + 0.5 = 1.5 at node 1, 1 + 1.5 = 2.5 at the root
    #        edge Qs: node 1 -> 2: 1 + 0.5 = 1.5, root -> 1: 1 + mean(0.5, 1.5) = 2 -> stats [1.5, 2]
    # sim 3: root: child 0 normalised 1 + 0.9*sqrt(2)/3*c > 0 + 0.1*sqrt(2)*c -> child 0; at node 1: child 0 has
    #        Q = 1.5 (normalised 0) + 0.9/2*c = 0.563 vs child 1 0 + 0.1*1*c = 0.125 -> node 2 again:
    #        node 2 is a leaf -> expand its child 0 (node 3): returns 1.5 (node 2), 2.5 (node 1), 3.5;
    #        edge Qs 1.5 (2 -> 3), 1 + 1 = 2 (1 -> 2), 1 + 1.5 = 2.5 (root -> 1) -> stats [1.5, 2.5]
    assert t.num_nodes[0] == 4
    assert t.node_parents[0].tolist() == [-1, 0, 1, 2]
    assert t.node_visits[0].tolist() == [4, 3, 2, 1]
    np.testing.assert_allclose(t.node_values[0], [(0 + 1.5 + 2.5 + 3.5) / 4, (0.5 + 1.5 + 2.5) / 3,
                                                  (0.5 + 1.5) / 2, 0.5])
    np.testing.assert_allclose(out.root_q[0], [1 + 1.5, 0.0])
    np.testing.assert_allclose(t.min_max[0], [1.5, 2.5])
    np.testing.assert_allclose(t.children_prior[0, 3], [0.9, 0.1])


def test_max_depth_limits_the_tree():
    root, fn = bandit([0.1, 0.5, 0.9], terminal=False, value=1.0)
    out = search(root, fn, settings(3, 50, max_depth=1, discount=0.5), RNG(0))
    t = out.tree
    assert t.num_nodes[0] == 4 and t.node_depth[0].max() == 1
    np.testing.assert_allclose(out.root_q[0], np.array([0.1, 0.5, 0.9]) + 0.5)  # re-evaluated, same value
    out = search(root, fn, settings(3, 50, discount=0.5), RNG(0))
    assert out.tree.node_depth[0].max() > 1


def test_invalid_children_never_visited():
    root, fn = bandit([0.1, 5.0, 0.9, 0.2], batch=2)
    valid = np.array([[True, False, True, True], [True, True, True, True]])
    root = root._replace(valid=valid)
    out = search(root, fn, settings(4, 40, root_exploration_fraction=0.25), RNG(0))
    assert out.visit_counts[0, 1] == 0 and out.root_prior[0, 1] == 0.0
    assert np.argmax(out.visit_counts[1]) == 1
    assert (select_action(out) == [2, 1]).all()
    assert (select_action(out, 1.0, RNG(0)) != 1)[0]


# ---------------------------------------------------------------------------------------------
# discrete MuZero (K = 49, full expansion) and embedding storage


def test_discrete_full_expansion_49_actions():
    k, batch = 49, 3
    best = np.array([17, 3, 40])
    logits = 0.5 * np.random.default_rng(0).normal(size=(batch, k))
    logits[np.arange(batch), best] += 1.5  # mildly informative prior (about 8 % on the best action)

    def fn(params, rng, action, emb):
        a = action[:, 0].astype(int)
        reward = np.where(a == best, 1.0, 0.0)
        return RecurrentOutput(reward=reward, discount=np.ones(batch), prior_logits=logits, value=np.zeros(batch),
                               actions=_index_actions(batch, k)), emb

    root = RootOutput(prior_logits=logits, value=np.zeros(batch), embedding=np.zeros((batch, 4), np.float32),
                      actions=_index_actions(batch, k))
    out = search(root, fn, settings(k, 200, discount=0.9), RNG(0))
    assert (select_action(out) == best).all()
    assert (out.visit_counts[np.arange(batch), best] > 100).all()
    assert out.tree.node_depth.max() >= 2
    np.testing.assert_allclose(out.tree.children_prior[:, 1], masked_softmax(logits), rtol=1e-12)
    np.testing.assert_allclose(out.root_prior, masked_softmax(logits), rtol=1e-12)


def test_embeddings_are_stored_and_fed_back():
    k, batch = 3, 2

    def fn(params, rng, action, emb):  # emb [B, 2, 1] = (depth, path code)
        assert emb.shape == (batch, 2, 1) and emb.dtype == np.float32
        new = emb.copy()
        new[:, 0, 0] += 1
        new[:, 1, 0] = emb[:, 1, 0] * (k + 1) + action[:, 0] + 1
        return RecurrentOutput(reward=np.sin(new[:, 1, 0]), discount=np.ones(batch), prior_logits=np.zeros((batch, k)),
                               value=np.zeros(batch), actions=_index_actions(batch, k)), new

    root = RootOutput(prior_logits=np.zeros((batch, k)), value=np.zeros(batch),
                      embedding=np.zeros((batch, 2, 1), np.float32), actions=_index_actions(batch, k))
    t = search(root, fn, settings(k, 40, discount=0.9), RNG(0)).tree
    assert t.node_depth.max() >= 2
    for b in range(batch):
        for n in range(1, t.num_nodes[b]):
            p, a = t.node_parents[b, n], t.node_actions[b, n]
            assert t.embeddings[b, n, 0] == t.node_depth[b, n]
            assert t.embeddings[b, n, 1] == t.embeddings[b, p, 1] * (k + 1) + a + 1
            assert t.children_index[b, p, a] == n


# ---------------------------------------------------------------------------------------------
# priors and targets


def test_sampled_muzero_prior_with_duplicates():
    ids = np.array([[3, 3, 5, 7]])
    log_pi = np.log([[0.1, 0.1, 0.6, 0.3]])
    log_beta = np.log([[0.4, 0.4, 0.2, 0.4]])
    logits, valid = sampled_muzero_prior(log_pi, log_beta, ids)
    w = np.array([2 / 4 / 0.4 * 0.1, 0.0, 1 / 4 / 0.2 * 0.6, 1 / 4 / 0.4 * 0.3])
    assert valid.tolist() == [[True, False, True, True]]
    np.testing.assert_allclose(masked_softmax(logits, valid)[0], w / w.sum())
    logits_s, valid_s = sampled_muzero_prior(log_pi, log_beta, ids, duplicates="split")
    p = masked_softmax(logits_s, valid_s)[0]
    assert valid_s.all()
    np.testing.assert_allclose([p[0] + p[1], p[2], p[3]], [w[0], w[2], w[3]] / w.sum())
    # sampling from pi itself: the prior is the empirical beta_hat
    logits, valid = sampled_muzero_prior(log_pi, log_pi, ids)
    np.testing.assert_allclose(masked_softmax(logits, valid)[0], [0.5, 0.0, 0.25, 0.25])


def test_emts_root_prior_hand_computed_and_stable():
    f = np.array([[0.5, 0.3, 0.2]])
    e = np.array([[[0.1, 0.8, 0.1], [0.6, 0.2, 0.2]]])
    got = np.exp(emts_root_prior(np.log(f), np.log(e), 0.25))
    np.testing.assert_allclose(got, [[0.525, 0.425, 0.2]])
    np.testing.assert_allclose(emts_root_prior(np.log(f), np.log(e), 0.0), np.log(f))
    np.testing.assert_allclose(np.exp(emts_root_prior(np.log(f), np.log(e), 1.0)), [[0.6, 0.8, 0.2]])
    # huge and tiny log densities stay finite and ordered
    lp = emts_root_prior(np.array([[-1000.0, -2000.0]]), np.array([[[800.0, -5000.0]]]), 0.1)
    assert np.isfinite(lp).all() and lp[0, 0] > lp[0, 1]
    np.testing.assert_allclose(lp[0, 0], np.log(0.1) + 800.0)
    # normalised terms: gamma is a mixing weight over the K children
    got = np.exp(emts_root_prior(np.log(f), np.log(e) + 50.0, 0.25, normalize_terms=True))
    m = np.array([0.6, 0.8, 0.2])
    np.testing.assert_allclose(got, [0.25 * m / m.sum() + 0.75 * f[0]])


def test_emts_root_prior_weighted_max_over_experts():
    """Weights m_n scale each expert inside the max by m_n / max m: uniform weights are the
    paper's max, and a down-weighted sharp expert no longer leads where it peaks."""
    f = np.array([[0.5, 0.3, 0.2]])
    e = np.array([[[0.1, 0.8, 0.1], [0.6, 0.2, 0.2]]])
    np.testing.assert_allclose(emts_root_prior(np.log(f), np.log(e), 0.25, weights=np.array([2.0, 2.0])),
                               emts_root_prior(np.log(f), np.log(e), 0.25))
    got = np.exp(emts_root_prior(np.log(f), np.log(e), 0.25, weights=np.array([1.0, 0.25])))
    m = np.array([max(0.1, 0.15), max(0.8, 0.05), max(0.1, 0.05)])  # expert 1 at a quarter
    np.testing.assert_allclose(got, [0.25 * m + 0.75 * f[0]])
    np.testing.assert_allclose(np.exp(emts_root_prior(np.log(f), np.log(e), 1.0, weights=np.array([0.0, 1.0]))),
                               [[0.6, 0.2, 0.2]])  # weight 0: that expert never leads
    with pytest.raises(ValueError, match="weights"):
        emts_root_prior(np.log(f), np.log(e), 0.25, weights=np.array([1.0]))


def test_emts_root_sampling_mixture_and_density():
    rng = np.random.default_rng(0)
    b, n_exp, k = 4, 3, 2000
    net = np.zeros((b, k, 2))
    exp = np.broadcast_to((np.arange(n_exp, dtype=float) + 1)[None, :, None, None], (b, n_exp, k, 2)).copy()
    samples, source = emts_root_sampling_mixture(net, exp, 0.3, rng)
    assert samples.shape == (b, k, 2)
    assert abs((source >= 0).mean() - 0.3) < 0.02
    np.testing.assert_array_equal(samples[..., 0], np.where(source >= 0, source + 1, 0))
    for n in range(n_exp):
        assert abs((source == n).mean() - 0.1) < 0.02
    s2, src2 = emts_root_sampling_mixture(lambda r: net, lambda r: exp, 0.0, rng)
    assert (src2 == -1).all() and (s2 == 0).all()
    f = np.array([[0.5, 0.1]])
    e = np.array([[[0.2, 0.4], [0.6, 0.0]]])
    got = np.exp(emts_root_sampling_log_density(np.log(f), np.log(np.maximum(e, 1e-300)), 0.4))
    np.testing.assert_allclose(got, 0.4 * e.mean(axis=1) + 0.6 * f, rtol=1e-9)


def test_posterior_target_hand_computed():
    n = np.array([[3, 1, 0]])
    p_me = np.array([[0.2, 0.5, 0.3]])
    u = np.array([0.2 ** 2 * math.exp(3), 0.5 ** 2 * math.exp(1), 0.3 ** 2 * math.exp(0)])
    np.testing.assert_allclose(emts_posterior_target(n, np.log(p_me), 0.5)[0], u / u.sum())
    u = np.array([0.2 ** 2 * 0.75, 0.5 ** 2 * 0.25, 0.0])
    np.testing.assert_allclose(emts_posterior_target(n, np.log(p_me), 0.5, "linear")[0], u / u.sum())
    # huge counts: exp(N) would overflow without log space
    t = emts_posterior_target(np.array([[1000, 999]]), np.log([[0.5, 0.5]]), 1.0)
    np.testing.assert_allclose(t[0], [math.e / (1 + math.e), 1 / (1 + math.e)])
    # the expert prior pulls mass towards the expert child
    t = emts_posterior_target(np.array([[5, 5]]), np.log([[0.9, 0.1]]), 1.0)
    np.testing.assert_allclose(t[0], [0.9, 0.1])
    np.testing.assert_allclose(visit_count_target(np.array([[3, 1, 0], [0, 0, 0]])),
                               [[0.75, 0.25, 0.0], [1 / 3, 1 / 3, 1 / 3]])
    lp = fused_expert_log_density(np.log([[[0.2, 0.4], [0.6, 0.0001]]]), np.array([0.25, 0.75]))
    np.testing.assert_allclose(np.exp(lp), [[0.25 * 0.2 + 0.75 * 0.6, 0.25 * 0.4 + 0.75 * 0.0001]])


def test_dirichlet_noise_keeps_a_distribution():
    rng = np.random.default_rng(0)
    p = masked_softmax(rng.normal(size=(5, 7)))
    valid = rng.random((5, 7)) < 0.7
    valid[:, 0] = True
    q = add_dirichlet_noise(masked_softmax(np.log(p), valid), rng, 0.3, 0.25, valid)
    np.testing.assert_allclose(q.sum(axis=1), 1.0)
    assert (q >= 0).all() and (q[~valid] == 0).all()
    assert not np.allclose(q, masked_softmax(np.log(p), valid))
    np.testing.assert_allclose(add_dirichlet_noise(p, rng, 0.3, 0.0), p)
    np.testing.assert_allclose(add_dirichlet_noise(p, rng, 1e-300, 0.5).sum(axis=1), 1.0)  # underflow guard


# ---------------------------------------------------------------------------------------------
# determinism, select_action, settings, bench


def test_same_seed_same_output():
    from emts.search.bench import stand_in_problem

    root, fn = stand_in_problem(4, 5, 3)
    s = SearchSettings(num_simulations=30, num_samples=5, root_exploration_fraction=0.25)
    a, b, c = (search(root, fn, s, RNG(seed)) for seed in (7, 7, 8))
    for x, y in zip(a.tree, b.tree):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(a.visit_counts, b.visit_counts)
    assert not np.array_equal(a.root_prior, c.root_prior)


def test_select_action_ties_and_temperature():
    root, fn = bandit([1.0, 2.0, 2.0, 0.5])
    out = search(root, fn, settings(4, 4), RNG(0))  # every child once
    out = out._replace(visit_counts=np.array([[2, 3, 3, 1]]), root_q=np.array([[0.0, 1.0, 2.0, 0.0]]))
    assert select_action(out).tolist() == [2]  # tie on visits -> higher Q
    out = out._replace(root_q=np.array([[0.0, 1.0, 1.0, 0.0]]))
    assert select_action(out).tolist() == [1]  # tie on visits and Q -> lower index
    out = out._replace(visit_counts=np.array([[60, 30, 10, 0]]))
    rng = RNG(0)
    picks = np.array([select_action(out, 1.0, rng)[0] for _ in range(3000)])
    np.testing.assert_allclose(np.bincount(picks, minlength=4) / 3000, [0.6, 0.3, 0.1, 0.0], atol=0.03)
    picks = np.array([select_action(out, 0.5, rng)[0] for _ in range(3000)])
    np.testing.assert_allclose(np.bincount(picks, minlength=4) / 3000, np.array([36, 9, 1, 0]) / 46, atol=0.03)


def test_settings_and_shape_errors():
    with pytest.raises(ValueError):
        SearchSettings(normalization="global")
    with pytest.raises(ValueError):
        SearchSettings(num_simulations=0)
    root, fn = bandit([0.0, 1.0])
    with pytest.raises(ValueError, match="num_samples"):
        search(root, fn, settings(3, 2), RNG(0))


def test_bench_cli_prints_json():
    from emts.search import bench

    buf = io.StringIO()
    with redirect_stdout(buf):
        assert bench.main(["--batch", "2", "--simulations", "5", "--samples", "3", "--repeats", "1", "--json"]) == 0
    res = json.loads(buf.getvalue())
    assert res["batch"] == 2 and res["simulations"] == 5 and res["root_simulations_per_second"] > 0
    parser = argparse.ArgumentParser()
    bench.register_bench(parser.add_subparsers(dest="cmd"))
    args = parser.parse_args(["search", "--batch", "3", "--json"])
    assert args.batch == 3 and args.json and callable(args.func)


def test_reserved_prior_mass_lets_pUCT_find_a_child_that_P_adj_ignores():
    """A hard-brake primitive has P_adj ~ 0 (no density of f or the experts there): pUCT never
    visits it even when it pays most. Reserving it a share of the prior mass fixes that."""
    from emts.training.adapters import reserve_prior_mass

    logits = np.log(np.array([[0.3, 0.3, 0.2, 0.2 - 1e-12, 1e-12]]))  # the last child: P_adj ~ 0
    reserved = np.array([[False, False, False, False, True]])
    got = reserve_prior_mass(logits, reserved, 0.2)
    p = np.exp(got[0])
    np.testing.assert_allclose(p, [0.24, 0.24, 0.16, 0.16, 0.2], atol=1e-9)  # the rest keep their ratios
    two = reserve_prior_mass(np.zeros((2, 4)), np.array([[1, 1, 0, 0], [0, 0, 0, 0]], bool), 0.5)
    np.testing.assert_allclose(np.exp(two[0]), [0.25] * 4)
    np.testing.assert_array_equal(two[1], 0.0)  # nothing reserved: unchanged
    with pytest.raises(ValueError):
        reserve_prior_mass(logits, reserved, 1.0)
    rewards = [0.5, 0.4, 0.3, 0.2, 1.0]
    root, fn = bandit(rewards, prior_logits=logits[0])
    plain = search(root, fn, settings(5, 100), RNG(0))
    assert plain.visit_counts[0, 4] == 0 and select_action(plain)[0] == 0
    root, fn = bandit(rewards, prior_logits=got[0])
    fixed = search(root, fn, settings(5, 100), RNG(0))
    assert select_action(fixed)[0] == 4 and fixed.visit_counts[0, 4] > 50
