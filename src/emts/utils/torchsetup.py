"""Process-wide torch settings for CPU work."""

from __future__ import annotations


def setup_torch(threads: int = 1) -> None:
    """``threads`` intra-op threads, and denormal floats flushed to zero.

    Why the flush: weight decay drives unused weights towards zero, into the denormal range,
    and x86 arithmetic on denormals is 10-100x slower. Measured on a 20 k-step EMTS
    checkpoint (92 667 weights below 1e-30): a forward and backward pass of the
    representation at batch 64 took 0.50 s without the flush and 0.088 s with it (a fresh
    network: 0.126 s / 0.089 s). Values below about 1.2e-38 become 0.
    """
    import torch

    torch.set_num_threads(int(threads))
    torch.set_flush_denormal(True)


def native_bf16() -> bool:
    """Whether this CPU runs bfloat16 convolutions natively (oneDNN with AVX-512 BF16 or AMX);
    elsewhere bf16 autocast is emulated and slower than float32."""
    import torch

    try:
        return bool(torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def resolve_conv_bf16(setting: str) -> bool:
    """``auto`` | ``on`` | ``off`` -> whether the representation's convolutions run in bf16."""
    if setting == "auto":
        return native_bf16()
    return setting == "on"
