"""Training checkpoints: model, optimiser, counters, schedules, RNG states, replay manifest.

Layout of a run directory::

    RUN/checkpoints/latest.json            {"name": "ckpt_0000012345"} (written last, atomically)
    RUN/checkpoints/ckpt_0000012345/
        model.safetensors                  MuZeroNet.save (weights + network config)
        trainer.safetensors                Adam state + torch RNG states (tensors), JSON metadata
        state.json                         counters, config, schedule values, numpy RNG states, replay manifest
    RUN/replay/chunk_*.npz                 replay trajectories (ReplayStore)

Every file is written atomically and ``latest.json`` is replaced only after the whole
checkpoint directory is complete, so a run killed at any moment (even by SIGKILL) resumes
from its last complete checkpoint. Nothing here unpickles: safetensors, JSON and npz with
``allow_pickle=False`` only.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import torch

from emts.errors import UserError
from emts.utils.io import atomic_write_json, load_checkpoint, save_checkpoint

TRAINER_KIND = "emts_trainer_state"


def checkpoints_dir(run_dir: Path) -> Path:
    return Path(run_dir) / "checkpoints"


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    """The newest complete checkpoint directory of a run, or None."""
    d = checkpoints_dir(Path(run_dir))
    pointer = d / "latest.json"
    if not pointer.is_file():
        return None
    try:
        name = json.loads(pointer.read_text())["name"]
    except (ValueError, KeyError, OSError):
        raise UserError(f"{pointer} is corrupt; remove it to resume from scratch") from None
    path = d / name
    if not (path / "state.json").is_file():
        raise UserError(f"checkpoint {path} named by {pointer} is missing")
    return path


def optimizer_tensors(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict]:
    sd = opt.state_dict()
    tensors = {}
    for pid, st in sd["state"].items():
        for key, val in st.items():
            tensors[f"opt.{pid}.{key}"] = val if torch.is_tensor(val) else torch.tensor(val)
    groups = [{k: (list(v) if isinstance(v, tuple) else v) for k, v in g.items()} for g in sd["param_groups"]]
    return tensors, {"param_groups": groups}


def load_optimizer(opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], meta: dict) -> None:
    state: dict[int, dict[str, Any]] = {}
    for name, val in tensors.items():
        if not name.startswith("opt."):
            continue
        _, pid, key = name.split(".", 2)
        state.setdefault(int(pid), {})[key] = val
    groups = []
    for g in meta["param_groups"]:
        groups.append({k: (tuple(v) if k == "betas" else v) for k, v in g.items()})
    opt.load_state_dict({"state": state, "param_groups": groups})


def save_training_checkpoint(run_dir: Path, name: str, net, optimizer, rng_tensors: dict[str, torch.Tensor],
                             state: dict, keep: int = 2) -> Path:
    """Write checkpoint ``name`` and point ``latest.json`` at it; keep the ``keep`` newest."""
    d = checkpoints_dir(run_dir)
    path = d / name
    path.mkdir(parents=True, exist_ok=True)
    net.save(path / "model.safetensors", metadata={"algo": state.get("config", {}).get("algo")})
    tensors, opt_meta = optimizer_tensors(optimizer)
    tensors.update({f"rng.{k}": v for k, v in rng_tensors.items()})
    save_checkpoint(path / "trainer.safetensors", tensors, {"kind": TRAINER_KIND, **opt_meta})
    atomic_write_json(path / "state.json", state)
    atomic_write_json(d / "latest.json", {"name": name})
    ckpts = sorted(p for p in d.glob("ckpt_*") if p.is_dir())
    for old in ckpts[:-keep]:
        if old.name != name:
            shutil.rmtree(old, ignore_errors=True)
    return path


def kept_checkpoint_states(run_dir: Path) -> list[dict]:
    out = []
    for p in sorted(checkpoints_dir(run_dir).glob("ckpt_*")):
        f = p / "state.json"
        if f.is_file():
            try:
                out.append(json.loads(f.read_text()))
            except ValueError:
                pass
    return out


def read_training_checkpoint(path: Path) -> tuple[dict, dict[str, torch.Tensor], dict]:
    """(state.json, trainer tensors, trainer metadata) of a checkpoint directory."""
    try:
        state = json.loads((path / "state.json").read_text())
    except (OSError, ValueError):
        raise UserError(f"checkpoint state {path / 'state.json'} is missing or corrupt") from None
    tensors, meta = load_checkpoint(path / "trainer.safetensors", kind=TRAINER_KIND)
    return state, tensors, meta
