"""``RUN/best/``: the network of a run's best evaluation so far (what ``emts experiment ship`` ships).

The trainer updates it right after the checkpoint that follows each evaluation, so no
evaluation can be missed (a watcher polling the run could see only a later checkpoint)::

    RUN/best/model.safetensors   that checkpoint's network
    RUN/best/state.json          {"config", "counters", "evals": [the evaluation], "checkpoint": its name}

Best means the highest success, then completion, then the later evaluation. Light on
imports (no torch): the experiment runner and ``emts experiment ship`` read it too.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from emts.utils.io import atomic_write_json

BEST_DIR = "best"


def eval_key(row: dict) -> tuple:
    return float(row.get("success_rate", 0)), float(row.get("completion_rate", 0)), float(row["env_steps"])


def best_eval_of(run_dir: Path) -> dict | None:
    try:
        return json.loads((Path(run_dir) / BEST_DIR / "state.json").read_text())["evals"][-1]
    except (OSError, ValueError, KeyError, IndexError, TypeError):
        return None


def update_best(run_dir: Path, ckpt: Path) -> dict | None:
    """Copy checkpoint ``ckpt`` to RUN/best/ if it was taken right after an evaluation that beats
    RUN/best/'s; returns the best evaluation so far."""
    run_dir, ckpt = Path(run_dir), Path(ckpt)
    best = best_eval_of(run_dir)
    st = json.loads((ckpt / "state.json").read_text())
    if not st.get("evals"):
        return best
    last = st["evals"][-1]
    if last["env_steps"] != st["counters"]["env_steps"] or (best is not None and eval_key(last) <= eval_key(best)):
        return best
    tmp = run_dir / f".{BEST_DIR}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    shutil.copy2(ckpt / "model.safetensors", tmp / "model.safetensors")
    atomic_write_json(tmp / "state.json", {"config": st["config"], "counters": st["counters"], "evals": [last],
                                           "checkpoint": ckpt.name})
    old = run_dir / f".{BEST_DIR}.old"  # swap in: RUN/best/ is always whole, old or new
    shutil.rmtree(old, ignore_errors=True)
    best_dir = run_dir / BEST_DIR
    if best_dir.exists():
        best_dir.rename(old)
    tmp.rename(best_dir)
    shutil.rmtree(old, ignore_errors=True)
    return last
