"""MuZero's value/reward scaling and categorical (two-hot) supports.

Value and reward heads predict a categorical distribution over the integers ``[-S, S]`` of the
*transformed* scalar ``h(x) = sign(x) (sqrt(|x| + 1) - 1) + eps x`` (MuZero appendix F,
``eps = 0.001``). A scalar target is encoded as the two-hot vector on the two integers
around ``h(x)``; a prediction is decoded as ``h^-1(E[support])``.

Both directions are written without catastrophic cancellation:

* ``h(x) = x / (sqrt(|x| + 1) + 1) + eps x``  (since ``sqrt(a + 1) - 1 = a / (sqrt(a + 1) + 1)``)
* ``h^-1(y) = d (|d| + 2)`` with ``d = 2y / (1 + 2 eps + sqrt(1 + 4 eps (1 + eps + |y|)))``,
  where ``d = sign(x)(sqrt(|x| + 1) - 1)``: the root of ``eps d^2 + (1 + 2 eps) |d| - |y| = 0``
  in its rationalised form, exact at ``y = 0`` and accurate for all ``y``.
"""

from __future__ import annotations

import torch
from torch import Tensor

EPS = 0.001

_SUPPORT_CACHE: dict[tuple[int, torch.dtype, torch.device], Tensor] = {}


def scale_transform(x: Tensor, eps: float = EPS) -> Tensor:
    """``h(x) = sign(x)(sqrt(|x|+1) - 1) + eps x`` (elementwise)."""
    return x / (torch.sqrt(x.abs() + 1.0) + 1.0) + eps * x


def inverse_scale_transform(y: Tensor, eps: float = EPS) -> Tensor:
    """Exact inverse of :func:`scale_transform` (elementwise)."""
    # den/2 = (1 + 2 eps + sqrt(1 + 4 eps (1 + eps + |y|))) / 2 = 1/2 + eps + sqrt(1/4 + eps (1 + eps + |y|))
    half_den = torch.sqrt(y.abs().mul_(eps).add_(0.25 + eps * (1.0 + eps))) + (0.5 + eps)
    d = y / half_den
    return d * d.abs().add_(2.0)


def support_vector(support_size: int, dtype: torch.dtype = torch.float32,
                   device: torch.device | str = "cpu") -> Tensor:
    """The integers ``[-S, ..., S]`` as a (cached, read-only by convention) 1-D tensor."""
    key = (int(support_size), dtype, torch.device(device))
    vec = _SUPPORT_CACHE.get(key)
    if vec is None:
        vec = torch.arange(-support_size, support_size + 1, dtype=dtype, device=device)
        _SUPPORT_CACHE[key] = vec
    return vec


def support_size_of(logits: Tensor) -> int:
    n = logits.shape[-1]
    if n % 2 != 1:
        raise ValueError(f"a support has an odd number of bins (2S+1), got {n}")
    return (n - 1) // 2


def scalar_to_support(x: Tensor, support_size: int, *, transform: bool = True, eps: float = EPS) -> Tensor:
    """Two-hot encoding ``[..., 2S+1]`` of ``h(x)`` (or of ``x`` if ``transform=False``).

    Values whose transform falls outside ``[-S, S]`` are clipped to the edge bin.
    """
    y = scale_transform(x, eps) if transform else x
    y = y.clamp(-support_size, support_size)
    low = y.floor()
    frac = y - low
    idx = (low + support_size).long()
    out = torch.zeros(*x.shape, 2 * support_size + 1, dtype=x.dtype, device=x.device)
    out.scatter_(-1, idx.unsqueeze(-1), (1.0 - frac).unsqueeze(-1))
    # At the upper edge (y == S) idx + 1 would overflow; its weight (frac) is 0 there anyway.
    upper = (idx + 1).clamp_(max=2 * support_size)
    out.scatter_add_(-1, upper.unsqueeze(-1), frac.unsqueeze(-1))
    return out


def support_expectation(probs: Tensor) -> Tensor:
    """``E[support]`` of probabilities over ``[-S, S]`` (last dim), in transformed space."""
    return probs @ support_vector(support_size_of(probs), probs.dtype, probs.device)


def support_to_scalar(logits: Tensor, *, transform: bool = True, eps: float = EPS) -> Tensor:
    """Decode logits ``[..., 2S+1]`` to scalars ``[...]``: ``h^-1(sum softmax(logits) * support)``."""
    y = support_expectation(torch.softmax(logits, dim=-1))
    return inverse_scale_transform(y, eps) if transform else y


def support_cross_entropy(logits: Tensor, target: Tensor, *, transform: bool = True, eps: float = EPS) -> Tensor:
    """Cross-entropy ``[...]`` between predicted logits ``[..., 2S+1]`` and scalar targets ``[...]``."""
    probs = scalar_to_support(target, support_size_of(logits), transform=transform, eps=eps)
    return -(probs * torch.log_softmax(logits, dim=-1)).sum(-1)


def max_representable(support_size: int, eps: float = EPS) -> float:
    """Largest ``|x|`` whose transform still fits in the support (``h^-1(S)``)."""
    return float(inverse_scale_transform(torch.tensor(float(support_size), dtype=torch.float64), eps))


__all__ = [
    "EPS", "scale_transform", "inverse_scale_transform", "support_vector", "support_size_of",
    "scalar_to_support", "support_expectation", "support_to_scalar", "support_cross_entropy",
    "max_representable",
]
