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


# -- a run's whole training state -------------------------------------------------------------------
STATE_FORMAT = 1


class RunRandomness:
    """Every random stream of a run, so a resumed run draws what the uninterrupted one would:
    the self-play, evaluation (and reanalysis) actors' torch and numpy generators, the learner's
    torch generator, the replay sampler and the episode-seed generator (and torch's global state)."""

    def __init__(self, actor, eval_actor, learner, sample_rng, seed_rng, reanalyse_actor=None):
        self.actor, self.eval_actor, self.learner = actor, eval_actor, learner
        self.sample_rng, self.seed_rng = sample_rng, seed_rng
        self.actors = {"actor": actor, "eval_actor": eval_actor}
        if reanalyse_actor is not None:
            self.actors["reanalyse_actor"] = reanalyse_actor

    def numpy_states(self) -> dict:
        return {**{k: a.rng.bit_generator.state for k, a in self.actors.items()},
                "sample": self.sample_rng.bit_generator.state, "seeds": self.seed_rng.bit_generator.state}

    def torch_states(self) -> dict[str, torch.Tensor]:
        return {**{k: a.gen.get_state() for k, a in self.actors.items()},
                "learner": self.learner.gen.get_state(), "torch_global": torch.get_rng_state()}

    def restore(self, numpy_states: dict, tensors: dict[str, torch.Tensor]) -> None:
        self.learner.gen.set_state(tensors["rng.learner"])
        torch.set_rng_state(tensors["rng.torch_global"])
        for key, actor in self.actors.items():
            if f"rng.{key}" in tensors:  # a run that turned reanalysis on at a resume has no stream for it yet
                actor.gen.set_state(tensors[f"rng.{key}"])
                actor.rng.bit_generator.state = numpy_states[key]
        for gen, key in ((self.sample_rng, "sample"), (self.seed_rng, "seeds")):
            gen.bit_generator.state = numpy_states[key]


SEARCHES_FILE = "searches.npz"  # reanalysed search statistics of the live replay (targets.reanalyse_fraction)


def save_run(run_dir: Path, env_steps: int, state: dict, net, optimizer, randomness: RunRandomness, replay, store,
             keep: int, searches: bool = False) -> Path:
    """One checkpoint of a run: ``state`` (config, counters, schedules, evaluations, components;
    JSON) plus the replay synced to its chunk files, the RNG states, the network and the
    optimiser; replay chunks no kept checkpoint names are deleted. ``searches``: also the live
    replay's search statistics (chunks are written once; reanalysis rewrites those fields)."""
    state = {"format": STATE_FORMAT, **state, "replay": store.sync(replay), "rng": randomness.numpy_states()}
    if searches:  # inside the checkpoint directory before latest.json names it
        import numpy as np

        from emts.utils.io import atomic_path

        path = checkpoints_dir(run_dir) / f"ckpt_{env_steps:012d}"
        path.mkdir(parents=True, exist_ok=True)
        with atomic_path(path / SEARCHES_FILE, suffix=".tmp.npz") as tmp:
            np.savez(tmp, **replay.search_snapshot())
    path = save_training_checkpoint(run_dir, f"ckpt_{env_steps:012d}", net, optimizer, randomness.torch_states(), state,
                                    keep=keep)
    live = {ch["file"] for st in kept_checkpoint_states(run_dir) for ch in st.get("replay", {}).get("chunks", [])}
    for f in (Path(run_dir) / "replay").glob("chunk_*.npz"):
        if f.name not in live:
            f.unlink(missing_ok=True)
    return path


def restore_run(ckpt: Path, state: dict, net, network_config, optimizer, randomness: RunRandomness, store,
                capacity: int):
    """Load a checkpoint written by :func:`save_run` into the run's parts; returns its replay buffer."""
    if state.get("format") != STATE_FORMAT:
        raise UserError(f"checkpoint {ckpt} has state format {state.get('format')!r}, expected {STATE_FORMAT}")
    from emts.networks.muzero import MuZeroNet

    net.load_state_dict(MuZeroNet.load(ckpt / "model.safetensors", expected=network_config).state_dict())
    _, tensors, meta = read_training_checkpoint(ckpt)
    load_optimizer(optimizer, tensors, meta)
    randomness.restore(state["rng"], tensors)
    buf = store.restore(state["replay"], capacity)
    if (ckpt / SEARCHES_FILE).is_file():
        import numpy as np

        try:
            with np.load(ckpt / SEARCHES_FILE, allow_pickle=False) as z:
                buf.apply_search_snapshot({k: z[k] for k in z.files})
        except Exception as exc:
            raise UserError(f"{ckpt / SEARCHES_FILE} is corrupt ({type(exc).__name__}); resume from an earlier "
                            "checkpoint") from None
    return buf


def drop_interrupted_checkpoints(run_dir: Path, latest: Path) -> None:
    """A checkpoint directory newer than the one ``latest.json`` names is an interrupted write."""
    for d in checkpoints_dir(run_dir).glob("ckpt_*"):
        if d.is_dir() and d.name > latest.name:
            shutil.rmtree(d, ignore_errors=True)
