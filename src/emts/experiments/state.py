"""Where each cell stands, from the committed results first and the run's checkpoints second.

``results/<grid>/<scenario>/<algo>/seed<k>/`` is committed and survives a new machine;
``runs/<grid>/<scenario>/<algo>/seed<k>/`` (checkpoints, replay) may vanish. A cell is

* ``done``    when its committed evaluation curve reached the budget (whatever runs/ holds);
* ``partial`` when it has a committed curve or a checkpoint short of the budget (or a finished
  checkpoint not exported yet);
* ``missing`` otherwise.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path

from emts.experiments.grid import Cell

EVAL_CSV = "eval.csv"
# TrainConfig keys that change how a run executes or logs, not what it learns (eval.at_start: whether
# the untrained network is evaluated too)
EXECUTION_KEYS = ("env_steps", "threads", "conv_bf16", "log.", "checkpoint.", "selfplay.workers", "selfplay.groups",
                  "selfplay.worker_timeout_s", "eval.workers", "eval.groups", "eval.at_start")


@dataclass(frozen=True)
class Layout:
    """Where a grid's committed results and its (disposable) run directories live."""

    results: Path  # results/<grid>
    runs: Path  # runs/<grid>

    def results_dir(self, cell: Cell) -> Path:
        return self.results / cell.scenario / cell.algo / f"seed{cell.seed}"

    def run_dir(self, cell: Cell) -> Path:
        return self.runs / cell.scenario / cell.algo / f"seed{cell.seed}"

    def sibling(self, grid_name: str) -> "Layout":
        """The layout of another grid beside this one (results/<name>, runs/<name>): a continued grid's parent."""
        return Layout(self.results.parent / grid_name, self.runs.parent / grid_name)


@dataclass(frozen=True)
class CellState:
    cell: Cell
    state: str  # done | partial | missing
    env_steps: int  # the furthest of the committed curve and the checkpoint
    committed_env_steps: int  # last evaluation in results/ (-1: none)
    checkpoint_env_steps: int  # latest checkpoint in runs/ (-1: none)
    last_eval: dict
    config_changed: tuple[str, ...]  # settings the grid now gives differently from the committed run's
    checkpoint_evaluated: bool = False  # the latest checkpoint's network was evaluated at its env steps

    def to_json(self, layout: Layout) -> dict:
        return {"algo": self.cell.algo, "scenario": self.cell.scenario, "seed": self.cell.seed, "state": self.state,
                "env_steps": self.env_steps, "budget": self.cell.env_steps, "last_eval": self.last_eval,
                "committed_env_steps": self.committed_env_steps, "checkpoint_env_steps": self.checkpoint_env_steps,
                "config_changed": list(self.config_changed), "results_dir": str(layout.results_dir(self.cell)),
                "run_dir": str(layout.run_dir(self.cell))}


def final_path(layout: Layout, cell: Cell, name: str) -> Path:
    """The committed result of the cell's final evaluation ``name`` (grid key final_evaluations)."""
    return layout.results_dir(cell) / f"final_{name}.json"


def final_summaries(layout: Layout, cell: Cell, names) -> dict:
    out = {}
    for name in names:
        try:
            s = json.loads(final_path(layout, cell, name).read_text())["summary"]
            out[name] = {k: s.get(k) for k in ("episodes", "success_rate", "completion_rate", "crash_rate",
                                               "out_of_road_rate", "timeout_rate")}
        except (OSError, ValueError, KeyError):
            out[name] = None
    return out


def _num(v):
    try:
        f = float(v)
    except (TypeError, ValueError):
        return v
    return int(f) if f.is_integer() and "." not in str(v) and "e" not in str(v).lower() else f


def read_curve(path: Path) -> list[dict]:
    """Rows of an evaluation CSV with numbers parsed; [] if absent or unreadable."""
    if not path.is_file():
        return []
    try:
        with path.open(newline="") as f:
            rows = [{k: _num(v) for k, v in r.items()} for r in csv.DictReader(f)]
    except (OSError, csv.Error):
        return []
    return [r for r in rows if isinstance(r.get("env_steps"), (int, float))]


def checkpoint_state(run_dir: Path) -> dict | None:
    """The latest complete checkpoint's state.json of a run directory, or None."""
    from emts.errors import UserError
    from emts.training.checkpoint import latest_checkpoint

    try:
        ckpt = latest_checkpoint(run_dir)
        return json.loads((ckpt / "state.json").read_text()) if ckpt is not None else None
    except (UserError, OSError, ValueError):
        return None


def config_changes(old: dict, new: dict, prefix: str = "", defaults: dict | None = None) -> list[str]:
    """Leaf keys present in both configs whose values differ, except the execution-only ones. With
    ``defaults``, a key the stored config lacks (added to emts after that run) counts at its default,
    which is what the run used."""
    if defaults is not None:
        from emts.training.presets import merge

        old = merge(defaults, old)
    out = []
    for k in sorted(set(old) & set(new)):
        key = prefix + k
        if any(key == e or (e.endswith(".") and key.startswith(e)) for e in EXECUTION_KEYS):
            continue
        a, b = old[k], new[k]
        if isinstance(a, dict) and isinstance(b, dict):
            out.extend(config_changes(a, b, key + "."))
        elif a != b:
            out.append(key)
    return out


def cell_state(cell: Cell, layout: Layout, expected_config: dict | None = None) -> CellState:
    res = layout.results_dir(cell)
    committed = read_curve(res / EVAL_CSV)
    c_steps = int(max(r["env_steps"] for r in committed)) if committed else -1
    st = checkpoint_state(layout.run_dir(cell))
    k_steps = int(st["counters"]["env_steps"]) if st else -1
    if c_steps >= cell.env_steps:
        state = "done"
    elif committed or st is not None:
        state = "partial"
    else:
        state = "missing"
    last = committed[-1] if committed else {}
    run_evals = [e for e in (st or {}).get("evals", []) if e.get("env_steps", 0) <= k_steps]
    if run_evals and run_evals[-1]["env_steps"] > last.get("env_steps", -1):
        last = run_evals[-1]
    changed: tuple[str, ...] = ()
    if expected_config is not None:
        old = None
        if (res / "config.json").is_file():
            try:
                old = json.loads((res / "config.json").read_text())
            except ValueError:
                old = None
        if old is None and st is not None:
            old = st.get("config")
        if old is not None:
            from emts.config import to_dict
            from emts.training.config import TrainConfig

            changed = tuple(config_changes(old, expected_config, defaults=to_dict(TrainConfig())))
    evaluated = bool(st) and int(st["counters"].get("last_eval_steps", -1)) == k_steps
    return CellState(cell, state, max(c_steps, k_steps, 0), c_steps, k_steps, dict(last), changed, evaluated)
