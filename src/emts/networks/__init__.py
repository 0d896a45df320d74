"""MuZero-style networks shared by EMTS and the baselines.

* :mod:`emts.networks.support`: scaling transform ``h`` and categorical (two-hot) supports.
* :mod:`emts.networks.distributions`: tanh-squashed / plain Gaussian mixtures, categorical,
  and the raw-tensor helpers used by the search (:func:`sample_children`).
* :mod:`emts.networks.muzero`: :class:`MuZeroNet` (representation, dynamics, prediction) and
  its :class:`NetworkConfig`.
* ``python -m emts.networks.bench``: single-thread latency figures.
"""

from emts.networks.distributions import (
    Categorical,
    GaussianMixture,
    PolicySpec,
    TanhGaussianMixture,
    policy_distribution,
    policy_log_prob,
    sample_children,
    split_mixture_params,
)
from emts.networks.muzero import MuZeroNet, NetOutput, NetworkConfig, scale_gradient
from emts.networks.support import (
    inverse_scale_transform,
    scalar_to_support,
    scale_transform,
    support_cross_entropy,
    support_to_scalar,
)

__all__ = [
    "Categorical", "GaussianMixture", "PolicySpec", "TanhGaussianMixture", "policy_distribution", "policy_log_prob",
    "sample_children", "split_mixture_params", "MuZeroNet", "NetOutput", "NetworkConfig", "scale_gradient",
    "inverse_scale_transform", "scalar_to_support", "scale_transform", "support_cross_entropy", "support_to_scalar",
]
