"""The EMTS root: which K children the search starts from and their prior (numpy, batched).

Shapes: B roots, K children, N experts, M primitives, d latent width.

1. children (:func:`root_children`): K draws from ``beta = alpha mean_n pi_n + (1 - alpha) f``
   (``emts_root_sampling_mixture``); optionally the first N slots are the experts' latents
   themselves (their intentions; draws around them miss the skill an encoder drives alone),
   and optionally the last M slots are straight speed-profile
   primitives (hard brake, hold, brake, accelerate), which neither the experts nor f propose,
   and below ``primitive_stop_speed`` the braking ones are invalid (a stopped car's brakes are
   copies of "hold");
2. prior (:func:`root_prior_logits`): ``P_adj = gamma max_n pi_n + (1 - gamma) f`` (paper eq. 4;
   :func:`root_prior`) with every density taken in ``density_space``, the experts optionally
   weighted and each divided by its own peak inside the max (``equal_peaks``), then, if
   ``primitive_prior_share > 0``, that share of the prior mass reserved for the primitives
   (:func:`reserve_prior_mass`).

The caller (``emts.training.adapters.LatentSkillAdapter``) draws the samples and evaluates
the densities with the network and the experts; this module holds the arithmetic and the
options (:class:`RootParams`, built from the run's expert config by :meth:`RootParams.from_config`).
Like the rest of the search it imports no network and no torch.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from emts.search.priors import (
    emts_root_prior,
    emts_root_sampling_log_density,
    emts_root_sampling_mixture,
    sampled_muzero_prior,
)

# target mean throttle of each primitive in the order they fill the last slots: hard brake, hold, brake, accelerate
TARGET_THROTTLES = (-0.8, 0.0, -0.4, 0.5)
PRIMITIVE_SOURCE = -2  # ``source`` of a primitive child (-1 = network sample, n >= 0 = expert n)
NETWORK_SOURCE = -1


def source_names(source, expert_names) -> list[str]:
    """``source [K]`` of root children -> a name per child: ``network`` (a draw from f), the
    expert's name (its intention, or a draw from its density) or ``primitive``."""
    names = list(expert_names)
    return ["network" if s == NETWORK_SOURCE else "primitive" if s == PRIMITIVE_SOURCE else names[int(s)]
            for s in np.asarray(source).reshape(-1).tolist()]


LATENT_CLIP = 1.0 - 1e-6  # an expert latent as a child stays inside the box, where atanh is finite


class RootParams(NamedTuple):
    """Schedule values and options of the EMTS root at the current training step."""

    alpha: float = 0.0  # root sampling mixture weight of the experts
    gamma: float = 0.0  # prior boost weight of max_n pi_n
    prior_correction: str = "none"  # "none" (paper eq. 4) | "sampled_muzero"
    normalize_terms: bool = False
    expert_weights: tuple[float, ...] = ()  # m_n of p_ME and of the max in P_adj (empty = uniform)
    density_space: str = "pre_squash"  # "pre_squash" (u = atanh z) | "latent" (the box) for P_adj, beta and p_ME
    expert_children: bool = False  # the first N root children are the N experts' latents
    equal_peaks: bool = False  # in the max of P_adj each expert's density is divided by its own peak
    primitive_children: int = 0  # the last M root children are straight speed-profile primitives
    primitive_prior_share: float = 0.0  # > 0: the M primitives share this much root prior mass equally
    primitive_throttles: tuple[float, ...] = TARGET_THROTTLES  # target mean throttle of each primitive
    primitive_stop_speed: float = 0.0  # m/s: below it the braking primitives (throttle < 0) are invalid children

    @classmethod
    def from_config(cls, experts, env_steps: int) -> "RootParams":
        """The root at ``env_steps`` of a run whose expert config (``TrainConfig.experts``) is ``experts``."""
        e = experts
        return cls(alpha=e.alpha.value(env_steps), gamma=e.gamma.value(env_steps), prior_correction=e.prior_correction,
                   normalize_terms=e.normalize_prior_terms, expert_weights=tuple(e.weights),
                   density_space=e.density_space, expert_children=e.expert_children, equal_peaks=e.equal_peaks,
                   primitive_children=e.primitive_children,
                   primitive_prior_share=e.primitive_prior_share, primitive_throttles=tuple(e.primitive_throttles),
                   primitive_stop_speed=e.primitive_stop_speed)


def root_children(network_samples: np.ndarray, expert_samples: np.ndarray, params: RootParams,
                  rng: np.random.Generator, primitives: np.ndarray | None = None, speeds: np.ndarray | None = None,
                  expert_latents: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """The K children of B roots.

    ``network_samples [B, K, d]`` from f, ``expert_samples [B, N, K, d]`` from each expert,
    ``primitives [B, M', d]`` (the primitive table's latents at each root's speed, M' >= M),
    ``speeds [B]`` m/s, ``expert_latents [B, N, d]`` (the experts' intentions; needed with
    ``params.expert_children``). Returns ``(z [B, K, d] float32, source [B, K] int, valid [B, K] | None)``.
    """
    z, source = emts_root_sampling_mixture(network_samples, expert_samples, params.alpha, rng)
    z = np.ascontiguousarray(z, dtype=np.float32)
    k = z.shape[1]
    n = 0
    if params.expert_children:
        if expert_latents is None:
            raise ValueError("expert_children needs the experts' latents")
        n = min(int(expert_latents.shape[1]), k)
        z[:, :n] = np.clip(expert_latents[:, :n], -LATENT_CLIP, LATENT_CLIP)
        source = source.copy()
        source[:, :n] = np.arange(n)
    valid = None
    m = min(int(params.primitive_children), k - n, 0 if primitives is None else primitives.shape[1])
    if m > 0:
        z[:, k - m:] = primitives[:, :m]
        source = source.copy()
        source[:, k - m:] = PRIMITIVE_SOURCE
        if params.primitive_stop_speed > 0.0:
            # a stopped car's braking primitives are copies of "hold": keep one copy
            braking = np.asarray(params.primitive_throttles[:m], dtype=np.float64) < 0.0  # [m]
            stopped = np.asarray(speeds, dtype=np.float64) < params.primitive_stop_speed  # [B]
            valid = np.ones(z.shape[:2], dtype=bool)
            valid[:, k - m:] = ~(stopped[:, None] & braking[None, :])
    return z, source, valid


def root_prior_logits(log_f: np.ndarray, log_experts: np.ndarray, source: np.ndarray, params: RootParams,
                      log_jacobian: np.ndarray | None = None, log_peaks: np.ndarray | None = None
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Prior logits [B, K] of the root children and the expert log densities it used [B, N, K].

    ``log_f [B, K]``, ``log_experts [B, N, K]``: densities on the latent box at the children;
    ``log_peaks [B, N]``: each expert's log density at its own latent, in ``density_space``
    (needed with ``params.equal_peaks``);
    ``log_jacobian [B, K]`` = ``sum_d log(1 - z_d^2)``, added to every density when
    ``density_space = "pre_squash"`` (densities of ``u = atanh z``). Why: a tanh-squashed
    density on the box peaks at the box edges once its pre-squash spread exceeds 1/sqrt(2)
    (the shipped encoders' spreads are 0.4-1.0), so the box density favours extreme skills over
    the expert's intention; the pre-squash density peaks at it. Ratios such as ``P_adj / beta``
    are the same in both spaces.
    """
    log_f = np.asarray(log_f, dtype=np.float64)
    log_e = np.asarray(log_experts, dtype=np.float64)
    if params.density_space == "pre_squash":
        if log_jacobian is None:
            raise ValueError("density_space='pre_squash' needs the children's log_jacobian")
        log_f = log_f + log_jacobian
        log_e = log_e + log_jacobian[:, None, :]
    log_max_terms = log_e
    if params.equal_peaks:
        if log_peaks is None:
            raise ValueError("equal_peaks needs the experts' log densities at their own latents")
        log_max_terms = log_e - np.asarray(log_peaks, dtype=np.float64)[:, :, None]
    logits = root_prior(log_f, log_e, params, log_max_terms)
    if params.primitive_children and params.primitive_prior_share > 0.0:
        logits = reserve_prior_mass(logits, source == PRIMITIVE_SOURCE, params.primitive_prior_share)
    return logits, log_e


def root_prior(log_f: np.ndarray, log_experts: np.ndarray, params: RootParams,
               log_max_terms: np.ndarray | None = None) -> np.ndarray:
    """EMTS root prior logits [B, K] over K children drawn from the root sampling mixture beta.

    ``log P_adj = log(gamma max_n pi_n + (1 - gamma) f)`` (paper eq. 4). With
    ``prior_correction="sampled_muzero"`` the prior is Sampled MuZero's
    ``(beta_hat / beta) P_adj`` with ``beta = alpha mean_n pi_n + (1 - alpha) f`` (the density
    the children were drawn from) and ``beta_hat = 1/K`` per sample. Why: the K children are
    already concentrated where beta is high, so using ``P_adj`` directly would count that
    density twice (roughly ``beta * P_adj``); the correction makes the prior mass of a region
    approximate ``P_adj`` itself. Special cases: ``alpha = gamma = 0`` gives the uniform prior
    of Sampled MuZero; ``alpha = gamma`` with one expert gives uniform too (sampling already
    follows P_adj). ``prior_correction="none"`` passes ``log P_adj`` as is. ``log_max_terms
    [B, N, K]`` (default ``log_experts``) are the experts' terms of the max in ``P_adj``.
    """
    weights = np.asarray(params.expert_weights, dtype=np.float64) if params.expert_weights else None
    terms = log_experts if log_max_terms is None else log_max_terms
    log_adj = emts_root_prior(log_f, terms, params.gamma, normalize_terms=params.normalize_terms, weights=weights)
    if params.prior_correction == "none":
        return log_adj
    log_beta = emts_root_sampling_log_density(log_f, log_experts, params.alpha)
    k = log_f.shape[1]
    logits, _ = sampled_muzero_prior(log_adj, log_beta, np.broadcast_to(np.arange(k), log_f.shape), duplicates="split")
    return logits


def reserve_prior_mass(logits: np.ndarray, reserved: np.ndarray, share: float) -> np.ndarray:
    """Prior logits [B, K] in which the ``reserved`` children [B, K] bool share ``share`` of the
    mass equally and the others keep their relative prior, scaled to ``1 - share``.

    Why: a primitive such as a hard brake sits where neither f nor any expert puts density, so
    under ``P_adj`` its prior is ~0 and pUCT never visits it, however well the model values it.
    """
    if not 0.0 <= share < 1.0:
        raise ValueError(f"the reserved prior share must lie in [0, 1), got {share}")
    logits = np.asarray(logits, dtype=np.float64)
    reserved = np.asarray(reserved, dtype=bool)
    m = reserved.sum(axis=1, keepdims=True)  # [B, 1]
    rest = np.where(reserved, -np.inf, logits)
    top = rest.max(axis=1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):  # rows with nothing (or everything) reserved are kept below
        log_norm = top + np.log(np.exp(rest - top).sum(axis=1, keepdims=True))
        out = np.where(reserved, np.log(share / np.maximum(m, 1)), np.log1p(-share) + logits - log_norm)
    keep = (m == 0) | (m == logits.shape[1])
    return np.where(keep, logits, out)
