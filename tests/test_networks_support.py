import math

import pytest
import torch

from emts.networks.support import (
    inverse_scale_transform,
    max_representable,
    scalar_to_support,
    scale_transform,
    support_cross_entropy,
    support_expectation,
    support_to_scalar,
)


def _grid(dtype=torch.float64, top=1e5):
    pos = torch.cat([torch.tensor([0.0, 1e-9, 1e-6, 1e-3, 0.5, 1.0, 3.0]), torch.logspace(-4, math.log10(top), 400)])
    return torch.cat([-pos, pos]).unique().to(dtype)  # sorted, distinct


def test_scale_transform_known_values():
    x = torch.tensor([0.0, 3.0, -3.0, 8.0], dtype=torch.float64)
    expected = torch.tensor([0.0, 1.0 + 0.003, -1.0 - 0.003, 2.0 + 0.008], dtype=torch.float64)
    assert torch.allclose(scale_transform(x), expected, rtol=0, atol=1e-15)
    assert torch.all(torch.diff(scale_transform(_grid())) > 0)  # strictly increasing


def test_inverse_is_exact_float64():
    x = _grid()
    back = inverse_scale_transform(scale_transform(x))
    assert torch.allclose(back, x, rtol=1e-12, atol=1e-15)
    assert inverse_scale_transform(torch.zeros(1, dtype=torch.float64)).item() == 0.0
    # and in the other direction
    y = torch.linspace(-600, 600, 2401, dtype=torch.float64)
    assert torch.allclose(scale_transform(inverse_scale_transform(y)), y, rtol=1e-12, atol=1e-12)


def test_inverse_float32_relative_accuracy():
    x = _grid(torch.float32, top=1e4)
    back = inverse_scale_transform(scale_transform(x))
    assert ((back - x).abs() / x.abs().clamp(min=1.0)).max() < 2e-6
    # no cancellation near zero
    small = torch.tensor([1e-6, -1e-6, 1e-4], dtype=torch.float32)
    assert torch.allclose(inverse_scale_transform(scale_transform(small)), small, rtol=1e-5, atol=0)


def test_two_hot_structure_and_clipping():
    s = 10
    x = torch.tensor([0.0, 2.5, -7.3, 1e6, -1e6], dtype=torch.float64)
    p = scalar_to_support(x, s)
    assert p.shape == (5, 2 * s + 1)
    assert torch.allclose(p.sum(-1), torch.ones(5, dtype=torch.float64))
    assert ((p > 0).sum(-1) <= 2).all() and (p >= 0).all()
    assert p[3, -1] == 1.0 and p[4, 0] == 1.0  # clipped to the edges
    assert p[0, s] == 1.0


@pytest.mark.parametrize("support_size", [5, 20, 300])
def test_round_trip_through_support(support_size):
    lim = max_representable(support_size) * 0.999
    x = torch.linspace(-lim, lim, 1001, dtype=torch.float64)
    p = scalar_to_support(x, support_size)
    back = inverse_scale_transform(support_expectation(p))
    assert torch.allclose(back, x, rtol=1e-10, atol=1e-10)
    # through logits and support_to_scalar (log(0) = -inf logits are fine for softmax)
    back2 = support_to_scalar(torch.log(p))
    assert torch.allclose(back2, x, rtol=1e-10, atol=1e-10)


def test_round_trip_float32_and_batched_shapes():
    x = torch.randn(4, 3, dtype=torch.float32) * 50
    p = scalar_to_support(x, 20)
    assert p.shape == (4, 3, 41)
    back = support_to_scalar(torch.log(p))
    assert back.shape == (4, 3)
    assert torch.allclose(back, x, rtol=1e-4, atol=1e-4)


def test_no_transform_mode():
    x = torch.tensor([1.25, -3.5], dtype=torch.float64)
    p = scalar_to_support(x, 5, transform=False)
    assert torch.allclose(support_expectation(p), x)
    assert torch.allclose(support_to_scalar(torch.log(p), transform=False), x)


def test_cross_entropy_and_gradients():
    logits = torch.randn(6, 41, dtype=torch.float64, requires_grad=True)
    target = torch.randn(6, dtype=torch.float64) * 30
    ce = support_cross_entropy(logits, target)
    ref = -(scalar_to_support(target, 20) * torch.log_softmax(logits, -1)).sum(-1)
    assert torch.allclose(ce, ref)
    (ce.sum() + support_to_scalar(logits).sum()).backward()  # no in-place autograd errors
    assert torch.isfinite(logits.grad).all()
    x = torch.linspace(-50, 50, 11, dtype=torch.float64, requires_grad=True)
    inverse_scale_transform(scale_transform(x)).sum().backward()
    assert torch.allclose(x.grad, torch.ones_like(x))


def test_even_support_rejected():
    with pytest.raises(ValueError):
        support_to_scalar(torch.zeros(2, 40))
