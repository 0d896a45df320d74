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
