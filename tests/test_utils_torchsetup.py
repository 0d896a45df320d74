"""Process-wide torch settings: denormals are flushed (they made a trained network 5x slower)."""

from __future__ import annotations

import subprocess
import sys


def test_setup_torch_flushes_denormals_and_sets_threads():
    code = (
        "import torch\n"
        "x = torch.tensor([1e-39], dtype=torch.float32)\n"
        "before = float(x * 1.0)\n"
        "from emts.utils.torchsetup import setup_torch\n"
        "setup_torch(1)\n"
        "print(before > 0, float(x * 1.0) == 0.0, torch.get_num_threads())\n"
    )
    # a fresh interpreter: the flag is process-wide, so the test must not depend on (or change) this one
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.split() == ["True", "True", "1"]


def test_trainer_processes_flush_denormals(tmp_path):
    code = (
        "import torch\n"
        "from emts.config import from_dict\n"
        "from emts.training.config import TrainConfig\n"
        "from emts.training.presets import merge, preset_for\n"
        "from emts.training.trainer import Trainer\n"
        "cfg = from_dict(TrainConfig, merge(preset_for('emts', 'toy'), {'algo': 'emts', 'scenario': 'toy',"
        " 'log': {'progress': False, 'tensorboard': False}}))\n"
        f"Trainer(cfg, {str(tmp_path / 'run')!r})\n"
        "print(float(torch.tensor([1e-39]) * 1.0) == 0.0)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=True)
    assert out.stdout.split()[-1] == "True", out.stdout + out.stderr


def test_conv_bf16_setting_resolves():
    from emts.utils.torchsetup import native_bf16, resolve_conv_bf16

    assert resolve_conv_bf16("on") is True and resolve_conv_bf16("off") is False
    assert resolve_conv_bf16("auto") is native_bf16()


def test_bf16_convolutions_match_float32_to_bf16_rounding_and_train():
    """The representation with bf16 convolutions agrees with float32 to bf16's ~3 significant
    digits (a wrong cast or a dropped layer would not), gives float32 states, and its gradients
    reach the convolution weights."""
    import torch

    from emts.networks.muzero import MuZeroNet, NetworkConfig

    torch.manual_seed(0)
    net = MuZeroNet(NetworkConfig(hidden_channels=16, state_dim=32, hidden_dim=32))
    obs = torch.randint(0, 256, (4, 5, 84, 84), dtype=torch.uint8)
    ref = net.represent(obs)
    net.conv_bf16 = True
    low = net.represent(obs)
    assert low.dtype == torch.float32 and low.shape == ref.shape
    # layer-normed states (unit variance): bf16 rounding of the conv features moves them by ~1e-2
    err = float((low - ref).detach().abs().max())
    assert 0.0 < err < 0.1, err
    low.pow(2).sum().backward()
    first_conv = net.repr_conv[0].weight
    assert first_conv.grad is not None and first_conv.grad.dtype == torch.float32
    assert float(first_conv.grad.abs().sum()) > 0.0
