"""Root priors, root sampling and policy targets (pure numpy, vectorised over the batch).

All densities are handled as logs and combined with logsumexp, so peaked expert Gaussians
(densities far above 1) or far-away samples (densities underflowing to 0) stay finite.
Shapes: B batch, K children, N experts, A action width.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

_VISIT_TRANSFORMS = ("exp", "linear")


def _logsumexp(x: np.ndarray, axis: int, keepdims: bool = False) -> np.ndarray:
    m = np.max(x, axis=axis, keepdims=True)
    m_safe = np.where(np.isfinite(m), m, 0.0)
    with np.errstate(divide="ignore"):
        out = np.log(np.sum(np.exp(x - m_safe), axis=axis, keepdims=True)) + m_safe
    return out if keepdims else np.squeeze(out, axis=axis)


def _log_normalize(logits: np.ndarray, valid: np.ndarray | None) -> np.ndarray:
    """log-softmax over the last axis with invalid entries at -inf; an all -inf row -> uniform."""
    x = np.asarray(logits, dtype=np.float64)
    if valid is not None:
        valid = np.asarray(valid, dtype=bool)
        x = np.where(valid, x, -np.inf)
    lse = _logsumexp(x, axis=-1, keepdims=True)
    dead = ~np.isfinite(lse)
    if dead.any():
        fallback = np.zeros_like(x) if valid is None else np.where(valid, 0.0, -np.inf)
        x = np.where(dead, fallback, x)
        lse = _logsumexp(x, axis=-1, keepdims=True)
    return x - lse


def masked_softmax(logits: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """softmax(logits [B, K]) over the valid children (invalid -> 0; all -inf -> uniform)."""
    return np.exp(_log_normalize(logits, valid))


def add_dirichlet_noise(prior_probs: np.ndarray, rng: np.random.Generator, alpha: float, fraction: float,
                        valid: np.ndarray | None = None) -> np.ndarray:
    """``(1 - fraction) * prior + fraction * Dirichlet(alpha)`` per row of ``prior_probs [B, K]``.

    The Dirichlet is over the valid children only (invalid stay 0); rows stay distributions.
    """
    p = np.asarray(prior_probs, dtype=np.float64)
    valid = np.ones(p.shape, dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
    g = np.where(valid, rng.gamma(alpha, 1.0, size=p.shape), 0.0)
    tot = g.sum(axis=-1, keepdims=True)
    # gamma(alpha) underflows to 0 for tiny alpha: fall back to one uniform valid child per row
    bad = tot[..., 0] <= 0.0
    if bad.any():
        g[bad] = valid[bad].astype(np.float64)
        tot = g.sum(axis=-1, keepdims=True)
    noise = g / np.where(tot > 0.0, tot, 1.0)
    return (1.0 - fraction) * p + fraction * noise


def sampled_muzero_prior(log_pi: np.ndarray, log_beta: np.ndarray, sample_ids: np.ndarray,
                         duplicates: str = "merge") -> tuple[np.ndarray, np.ndarray]:
    """Sampled MuZero's prior ``(beta_hat / beta) * pi`` over K sampled children.

    * ``log_pi [B, K]``: log policy at each sample; ``log_beta [B, K]``: log density of the
      sampling distribution at each sample (``log_beta == log_pi`` when sampling from pi);
    * ``sample_ids [B, K]`` int: equal ids mark the same action (discrete index; for
      continuous samples pass ``arange(K)``); ``beta_hat(a) = count(a) / K``.
    * ``duplicates="merge"`` (Sampled MuZero: one child per distinct action): the first
      copy carries ``count/K / beta * pi``, later copies become invalid; ``"split"``: every
      copy stays valid with ``1/K / beta * pi`` (same total per action).

    Returns ``(prior_logits [B, K], valid [B, K])``; logits are log-normalised over valid.
    """
    log_pi = np.asarray(log_pi, dtype=np.float64)
    log_beta = np.asarray(log_beta, dtype=np.float64)
    ids = np.asarray(sample_ids)
    if ids.shape != log_pi.shape or log_beta.shape != log_pi.shape:
        raise ValueError(f"shapes differ: log_pi {log_pi.shape}, log_beta {log_beta.shape}, sample_ids {ids.shape}")
    k = log_pi.shape[-1]
    same = ids[..., :, None] == ids[..., None, :]  # [B, K, K]
    if duplicates == "merge":
        counts = same.sum(axis=-1)
        first = ~np.tril(same, k=-1).any(axis=-1)
        log_hat = np.log(counts / k)
        valid = first
    elif duplicates == "split":
        log_hat = np.full(log_pi.shape, -np.log(k))
        valid = np.ones(log_pi.shape, dtype=bool)
    else:
        raise ValueError(f"duplicates must be 'merge' or 'split', got {duplicates!r}")
    with np.errstate(invalid="ignore"):
        logits = log_hat - log_beta + log_pi
    logits = np.where(np.isnan(logits), -np.inf, logits)
    return _log_normalize(logits, valid), valid


def emts_root_prior(log_f: np.ndarray, log_experts: np.ndarray, gamma: float, normalize_terms: bool = False,
                    weights: np.ndarray | None = None) -> np.ndarray:
    """EMTS root prior ``P_adj = gamma * max_n pi_n(z|o) + (1 - gamma) * f(z|s)``, as log.

    ``log_f [B, K]``: log of the network's prior at each root child (the raw log density
    f(z|s) as in the paper, or a Sampled-MuZero-corrected log prior -- caller's choice);
    ``log_experts [B, N, K]``: log density of each expert at each child. Mixed in
    probability space (logaddexp). ``normalize_terms=True`` first normalises each of the
    two terms over the K children, so gamma is a true mixing weight even when the expert
    densities are on another scale (the paper's formula mixes raw densities: False).
    ``weights [N]`` (m_n of p_ME): the max is over ``(m_n / max_n m_n) pi_n``, so uniform
    weights give the paper's max and a poorly driving expert does not lead the prior merely
    because its spread is small (a narrow density peaks high).
    Returns ``log P_adj [B, K]`` (unnormalised; pass it as ``RootOutput.prior_logits``).
    """
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"gamma must lie in [0, 1], got {gamma}")
    log_f = np.asarray(log_f, dtype=np.float64)
    log_e = np.asarray(log_experts, dtype=np.float64)
    if log_e.ndim != 3 or log_e.shape[0] != log_f.shape[0] or log_e.shape[2] != log_f.shape[1]:
        raise ValueError(f"log_experts must be [B, N, K] for log_f {log_f.shape}, got {log_e.shape}")
    if weights is not None:
        w = np.asarray(weights, dtype=np.float64)
        if w.shape != (log_e.shape[1],) or (w < 0).any() or w.max() <= 0:
            raise ValueError(f"weights must be [N] = [{log_e.shape[1]}] non-negative, not all 0, got {w}")
        with np.errstate(divide="ignore"):
            log_e = log_e + np.log(w / w.max())[None, :, None]
    log_max = log_e.max(axis=1)
    if normalize_terms:
        log_f = _log_normalize(log_f, None)
        log_max = _log_normalize(log_max, None)
    if gamma == 0.0:
        return log_f.copy()
    if gamma == 1.0:
        return log_max
    return np.logaddexp(np.log(gamma) + log_max, np.log1p(-gamma) + log_f)


def emts_root_sampling_log_density(log_f: np.ndarray, log_experts: np.ndarray, alpha: float) -> np.ndarray:
    """log of the root sampling mixture ``alpha * mean_n pi_n(z|o) + (1 - alpha) * f(z|s)``.

    ``log_f [B, K]``, ``log_experts [B, N, K]`` -> ``[B, K]`` (e.g. ``log_beta`` for
    ``sampled_muzero_prior``).
    """
    log_f = np.asarray(log_f, dtype=np.float64)
    log_e = np.asarray(log_experts, dtype=np.float64)
    log_mean = _logsumexp(log_e, axis=1) - np.log(log_e.shape[1])
    if alpha == 0.0:
        return log_f.copy()
    if alpha == 1.0:
        return log_mean
    return np.logaddexp(np.log(alpha) + log_mean, np.log1p(-alpha) + log_f)


def emts_root_sampling_mixture(
    network_samples: np.ndarray | Callable[[np.random.Generator], np.ndarray],
    expert_samples: np.ndarray | Callable[[np.random.Generator], np.ndarray],
    alpha: float,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Draw K root children from ``alpha * mean_n pi_n + (1 - alpha) * f``.

    * ``network_samples``: ``[B, K, ...]`` pre-drawn samples from f, or a callable
      ``rng -> [B, K, ...]``;
    * ``expert_samples``: ``[B, N, K, ...]`` pre-drawn samples from each expert, or a
      callable ``rng -> [B, N, K, ...]``.

    For every child independently the source is an expert (uniform among the N) with
    probability ``alpha``, else the network; child k takes the k-th sample of its source.
    Returns ``(samples [B, K, ...], source [B, K] int: -1 = network, n = expert n)``.
    """
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must lie in [0, 1], got {alpha}")
    net = np.asarray(network_samples(rng) if callable(network_samples) else network_samples)
    exp = np.asarray(expert_samples(rng) if callable(expert_samples) else expert_samples)
    if exp.ndim != net.ndim + 1 or exp.shape[0] != net.shape[0] or exp.shape[2:] != net.shape[1:]:
        raise ValueError(f"expert_samples must be [B, N, K, ...] for network_samples {net.shape}, got {exp.shape}")
    b, n_exp, k = exp.shape[:3]
    use_expert = rng.random((b, k)) < alpha
    which = rng.integers(0, n_exp, size=(b, k))
    source = np.where(use_expert, which, -1)
    picked = np.take_along_axis(exp, which.reshape((b, 1, k) + (1,) * (exp.ndim - 3)), axis=1)[:, 0]
    mask = use_expert.reshape((b, k) + (1,) * (net.ndim - 2))
    return np.where(mask, picked, net), source


def fused_expert_log_density(log_experts: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """``log p_ME(z_k|o) = log sum_n m_n pi_n(z_k|o)`` from ``log_experts [B, N, K]``.

    ``weights [N]`` (m_n, default uniform 1/N; need not sum to 1). Returns ``[B, K]``.
    """
    log_e = np.asarray(log_experts, dtype=np.float64)
    n_exp = log_e.shape[1]
    w = np.full(n_exp, 1.0 / n_exp) if weights is None else np.asarray(weights, dtype=np.float64)
    if w.shape != (n_exp,) or (w < 0).any():
        raise ValueError(f"weights must be [N] = [{n_exp}] non-negative, got {w}")
    with np.errstate(divide="ignore"):
        return _logsumexp(log_e + np.log(w)[None, :, None], axis=1)


def visit_count_target(visit_counts: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """MuZero policy target ``N / sum N`` ([B, K]); a row without visits -> uniform over valid."""
    n = np.asarray(visit_counts, dtype=np.float64)
    if valid is not None:
        n = np.where(np.asarray(valid, dtype=bool), n, 0.0)
    tot = n.sum(axis=-1, keepdims=True)
    uniform = np.ones_like(n) if valid is None else np.asarray(valid, dtype=np.float64)
    uniform = uniform / np.maximum(uniform.sum(axis=-1, keepdims=True), 1.0)
    return np.where(tot > 0, n / np.where(tot > 0, tot, 1.0), uniform)


def emts_posterior_target(visit_counts: np.ndarray, log_p_me: np.ndarray, lam: float,
                          visit_transform: str = "exp", valid: np.ndarray | None = None) -> np.ndarray:
    """EMTS posterior policy target ``pi(z_k|s) ∝ p_ME(z_k|o)^(1/lambda) * w(z_k|s)``.

    ``w`` is the paper's ``exp(N) / sum exp(N)`` (``visit_transform="exp"``, literal) or
    MuZero's ``N / sum N`` (``"linear"``). ``visit_counts [B, K]``, ``log_p_me [B, K]``
    (e.g. ``fused_expert_log_density``), ``lam > 0``. Computed in log space; returns
    ``[B, K]`` rows summing to 1 (invalid children 0; a row with no mass -> uniform).
    """
    if lam <= 0.0:
        raise ValueError(f"lam must be > 0, got {lam}")
    if visit_transform not in _VISIT_TRANSFORMS:
        raise ValueError(f"visit_transform must be one of {_VISIT_TRANSFORMS}, got {visit_transform!r}")
    n = np.asarray(visit_counts, dtype=np.float64)
    if visit_transform == "exp":
        log_w = n  # the normaliser of w cancels in the final normalisation
    else:
        with np.errstate(divide="ignore"):
            log_w = np.log(n)
    return np.exp(_log_normalize(log_w + np.asarray(log_p_me, dtype=np.float64) / lam, valid))
