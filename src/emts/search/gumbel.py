"""Gumbel root of Gumbel MuZero (Danihelka et al., ICLR 2022), batched numpy over B roots.

With few simulations pUCT can leave the best of K children unvisited and its visit counts say
little about K children; Gumbel MuZero instead samples m root children without replacement
(Gumbel-top-m over the prior logits), spreads the simulations over them by sequential halving,
and acts with the child of ``argmax g + logits + sigma(q)`` among the most visited -- a policy
improvement in expectation even with 2 simulations. Below the root the search stays pUCT.

Shapes: ``B`` roots, ``K`` children per root, ``S`` simulations, ``m`` considered children.
Constants are mctx's defaults (``qtransform_completed_by_mix_value``)::

    sigma(q) = (maxvisit_init + max_a N(a)) * value_scale * rescale(completed q)
    completed q(a) = q(a) if N(a) > 0 else v_mix,
    v_mix = (v_net + sum_a N(a) * sum_{N(b)>0} pi(b) q(b) / sum_{N(b)>0} pi(b)) / (1 + sum_a N(a))
"""

from __future__ import annotations

import functools

import numpy as np

MAXVISIT_INIT = 50.0
VALUE_SCALE = 0.1
RESCALE_EPS = 1e-8


@functools.lru_cache(maxsize=64)
def considered_visits(max_considered: int, num_simulations: int) -> np.ndarray:
    """``[m + 1, S]`` int32: row ``c`` is the visit count a child must have to be simulated at
    each simulation when ``c`` children are considered (sequential halving: each phase gives
    every remaining child the same extra visits, then keeps the better half, never fewer than 2)."""
    table = np.zeros((max_considered + 1, num_simulations), dtype=np.int32)
    for m in range(1, max_considered + 1):
        log2m = int(np.ceil(np.log2(m))) if m > 1 else 1
        seq: list[int] = []
        visits = [0] * m
        considered = m
        while len(seq) < num_simulations:
            extra = max(1, int(num_simulations / (log2m * considered)))
            for _ in range(extra):
                seq.extend(visits[:considered])
                for i in range(considered):
                    visits[i] += 1
            considered = max(2, considered // 2)
        table[m] = seq[:num_simulations]
    return table


def completed_q(q: np.ndarray, visits: np.ndarray, prior: np.ndarray, valid: np.ndarray,
                raw_value: np.ndarray, value_scale: float = VALUE_SCALE) -> np.ndarray:
    """``sigma(completed q)`` [B, K] float64 (invalid children 0).

    ``q`` [B, K] edge Q of the root children, ``visits`` [B, K], ``prior`` [B, K] normalised,
    ``valid`` [B, K] bool, ``raw_value`` [B] the network's value of the root, ``value_scale``
    mctx's ``c_scale`` (0: Q does not count, the prior alone decides)."""
    seen = (visits > 0) & valid
    n_total = np.where(valid, visits, 0).sum(axis=1)
    p = np.maximum(prior, np.finfo(np.float64).tiny)
    p_seen = np.where(seen, p, 0.0).sum(axis=1)
    weighted = np.where(seen, p * q, 0.0).sum(axis=1) / np.where(p_seen > 0, p_seen, 1.0)
    v_mix = (raw_value + n_total * weighted) / (n_total + 1.0)
    completed = np.where(seen, q, v_mix[:, None])
    lo = np.where(valid, completed, np.inf).min(axis=1, keepdims=True)
    hi = np.where(valid, completed, -np.inf).max(axis=1, keepdims=True)
    rescaled = (completed - lo) / np.maximum(hi - lo, RESCALE_EPS)
    max_visit = np.where(valid, visits, 0).max(axis=1, keepdims=True)
    return np.where(valid, (MAXVISIT_INIT + max_visit) * value_scale * rescaled, 0.0)


def considered_score(considered_visit: np.ndarray, gumbel: np.ndarray, log_prior: np.ndarray,
                     sigma_q: np.ndarray, visits: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """``g + logits + sigma(q)`` [B, K] of the children whose visits equal ``considered_visit`` [B]
    (the others and the invalid ones -inf); logits are floored at -1e9 as in mctx."""
    score = np.maximum(-1e9, gumbel + log_prior + sigma_q)
    keep = valid & (visits == considered_visit[:, None])
    return np.where(keep, score, -np.inf)


def root_child(sim: int, num_simulations: int, max_considered: int, gumbel: np.ndarray, log_prior: np.ndarray,
               sigma_q: np.ndarray, visits: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Root child [B] int32 the simulation ``sim`` descends through (sequential halving)."""
    num_considered = np.minimum(max_considered, valid.sum(axis=1))
    table = considered_visits(max_considered, num_simulations)
    score = considered_score(table[num_considered, sim], gumbel, log_prior, sigma_q, visits, valid)
    # a root with no valid child (or, defensively, no child at the wanted count): best valid child
    fallback = np.where(valid, gumbel + log_prior, -np.inf)
    stuck = ~np.isfinite(score).any(axis=1)
    score[stuck] = fallback[stuck]
    out = np.argmax(score, axis=1).astype(np.int32)
    out[~valid.any(axis=1)] = -1
    return out


def final_choice(gumbel: np.ndarray, log_prior: np.ndarray, sigma_q: np.ndarray, visits: np.ndarray,
                 valid: np.ndarray) -> np.ndarray:
    """The action [B] int64: ``argmax g + logits + sigma(q)`` among the most visited valid children."""
    most = np.where(valid, visits, -1).max(axis=1)
    score = considered_score(most, gumbel, log_prior, sigma_q, visits, valid)
    return np.argmax(score, axis=1).astype(np.int64)


def improved_policy(log_prior: np.ndarray, sigma_q: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """``softmax(logits + sigma(completed q))`` [B, K] over the valid children: Gumbel MuZero's
    policy target."""
    z = np.where(valid, log_prior + sigma_q, -np.inf)
    z = z - z.max(axis=1, keepdims=True)
    e = np.where(valid, np.exp(z), 0.0)
    return e / e.sum(axis=1, keepdims=True)
