"""``emts experiment ship``: the best network of a scenario's cells into the package's assets.

Layout (what ``emts.load_agent("pretrained:<scenario>")`` and ``emts evaluate --policy
pretrained:<scenario>`` read; the folder has a checkpoint's shape, so the trained-agent loader
reads it as one)::

    src/emts/assets/agents/<scenario>/model.safetensors   the network: MuZeroNet.save's file (weights and
                                                          the network config in its metadata; no optimiser,
                                                          no replay; a few MB)
    src/emts/assets/agents/<scenario>/state.json          {"format": 1, "kind": "emts_pretrained_agent",
                                                           "config": the run's TrainConfig dict,
                                                           "counters": {"env_steps": N},  (the schedules' step)
                                                           "evals": [that network's evaluation row],
                                                           "source": {grid, cell, checkpoint, git_commit}}
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from emts.errors import UserError
from emts.experiments.grid import Grid
from emts.experiments.state import Layout
from emts.training.best import BEST_DIR, eval_key
from emts.utils.io import atomic_path, atomic_write_json

AGENT_FORMAT = 1
AGENT_KIND = "emts_pretrained_agent"
DEFAULT_AGENTS_DIR = Path(__file__).resolve().parents[1] / "assets" / "agents"


def _candidates(grid: Grid, layout: Layout, scenario: str, algo: str) -> list[tuple[dict, Path, str, dict]]:
    """(evaluation, checkpoint-like dir, cell id, state) of every cell's best network (or latest checkpoint)."""
    from emts.training.checkpoint import latest_checkpoint

    out = []
    for cell in grid.cells():
        if cell.scenario != scenario or cell.algo != algo:
            continue
        run = layout.run_dir(cell)
        for d in (run / BEST_DIR, None):
            if d is None:
                try:
                    d = latest_checkpoint(run) if run.is_dir() else None
                except UserError:
                    d = None
                if d is None:
                    continue
            try:
                st = json.loads((d / "state.json").read_text())
            except (OSError, ValueError):
                continue
            evals = [e for e in st.get("evals", []) if e.get("env_steps") == st["counters"]["env_steps"]]
            if evals and (d / "model.safetensors").is_file():
                out.append((evals[-1], d, cell.id, st))
                break
    return out


def _shipped_eval(meta: Path) -> dict | None:
    try:
        return json.loads(meta.read_text())["evals"][-1]
    except (OSError, ValueError, KeyError, IndexError, TypeError):
        return None


def ship_agent(grid: Grid, layout: Layout, scenario: str, algo: str = "emts", out_dir: Path | None = None,
               replace: bool = False) -> dict:
    """Ship the best network of the scenario's cells; an agent already shipped there with a higher
    (success, completion) stays unless ``replace``."""
    from emts.networks.muzero import MuZeroNet
    from emts.utils.run_info import git_commit

    if scenario not in grid.scenarios:
        raise UserError(f"grid {grid.name} has no scenario {scenario!r} (it has: {', '.join(grid.scenarios)})")
    cands = _candidates(grid, layout, scenario, algo)
    if not cands:
        raise UserError(f"no trained {algo} network for {scenario} under {layout.runs}: train its cells first "
                        f"(`emts experiment run {grid.source} --cells '{scenario}/{algo}/*'`)")
    ev, src, cell_id, st = max(cands, key=lambda c: eval_key(c[0]))
    MuZeroNet.load(src / "model.safetensors")  # a readable network, or a one-line error before anything is written
    out_dir = (Path(out_dir) if out_dir is not None else DEFAULT_AGENTS_DIR) / scenario
    weights, meta = out_dir / "model.safetensors", out_dir / "state.json"
    shipped = _shipped_eval(meta) if weights.is_file() else None
    if shipped is not None and not replace and eval_key(shipped)[:2] >= eval_key(ev)[:2]:
        return {"scenario": scenario, "algo": algo, "cell": cell_id, "kept": True, "agent": str(out_dir),
                "success_rate": shipped.get("success_rate"), "completion_rate": shipped.get("completion_rate"),
                "env_steps": shipped.get("env_steps"),
                "candidate": {"env_steps": ev.get("env_steps"), "success_rate": ev.get("success_rate"),
                              "completion_rate": ev.get("completion_rate")}}
    with atomic_path(weights) as tmp:
        shutil.copyfile(src / "model.safetensors", tmp)
    info = {"format": AGENT_FORMAT, "kind": AGENT_KIND, "config": st["config"],
            "counters": {"env_steps": int(st["counters"]["env_steps"])}, "evals": [ev],
            "source": {"grid": grid.name, "cell": cell_id, "checkpoint": st.get("checkpoint", src.name),
                       "git_commit": git_commit()}}
    atomic_write_json(meta, info)
    return {"scenario": scenario, "algo": algo, "cell": cell_id, "kept": False, "env_steps": info["counters"]["env_steps"],
            "success_rate": ev.get("success_rate"), "completion_rate": ev.get("completion_rate"),
            "agent": str(out_dir), "bytes": weights.stat().st_size}
