"""Atomic artifacts: written whole or not at all, with ordinary file permissions."""

import os
import stat

import pytest
import torch

from emts.utils.io import atomic_path, load_checkpoint, save_checkpoint


def _mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


def test_checkpoint_round_trip_has_umask_permissions(tmp_path):
    umask = os.umask(0o022)
    try:
        p = tmp_path / "m.safetensors"
        save_checkpoint(p, {"w": torch.arange(6.0).reshape(2, 3).t()}, {"kind": "test", "n": 3})  # non-contiguous
        assert _mode(p) == 0o644  # safetensors recreates the temp file; still 0666 & ~umask
        tensors, meta = load_checkpoint(p)
        assert torch.equal(tensors["w"], torch.arange(6.0).reshape(2, 3).t())
        assert meta["n"] == 3
    finally:
        os.umask(umask)


def test_failed_write_leaves_nothing(tmp_path):
    dest = tmp_path / "out.json"
    with pytest.raises(RuntimeError):
        with atomic_path(dest) as tmp:
            tmp.write_text("half")
            raise RuntimeError("writer died")
    assert not dest.exists() and list(tmp_path.iterdir()) == []
