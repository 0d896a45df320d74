"""A cell's committed results: small text files, never checkpoints or replay.

``results/<grid>/<scenario>/<algo>/seed<k>/``::

    eval.csv            the evaluation curve (one row per evaluation; up to the last checkpoint)
    eval_episodes.csv   one row per evaluation episode (which held-out seeds succeed, how each ends)
    train.csv           the training log (losses, rates, schedules)
    config.json         the run's full TrainConfig
    run_info.json       seed, package versions, git commit, command line of the latest session
    cell.json           grid, cell, budget, env steps reached, the best evaluation, every session
    superseded/<k>/     the files above from an earlier run of this cell whose checkpoints were lost
                        (runs/ replaced) before it finished: kept when the cell starts again from 0,
                        read by neither the status nor the figure

Rows a run logged after its last complete checkpoint are left out: a resumed run redoes them.
"""

from __future__ import annotations

import csv
import io
import json
import shutil
import time
from pathlib import Path

from emts.experiments.grid import Cell
from emts.experiments.state import EVAL_CSV, Layout, checkpoint_state, read_curve
from emts.utils.io import atomic_write_json, atomic_write_text

CSV_FILES = ("eval.csv", "eval_episodes.csv", "train.csv")
JSON_FILES = ("config.json", "run_info.json")
SUPERSEDED_DIR = "superseded"


def first_free(path_of) -> Path:
    """``path_of(k)`` for the smallest k = 1, 2, ... that does not exist yet."""
    k = 1
    while path_of(k).exists():
        k += 1
    return path_of(k)


def supersede_results(cell: Cell, layout: Layout) -> Path | None:
    """Move the cell's committed files into ``superseded/<k>/`` (k = 1, 2, ...) before the cell
    trains again from 0, so the restart never overwrites the curve a lost run committed; None
    if nothing was committed."""
    res = layout.results_dir(cell)
    files = [p for p in sorted(res.iterdir()) if p.is_file()] if res.is_dir() else []
    if not files:
        return None
    dest = first_free(lambda k: res / SUPERSEDED_DIR / str(k))
    dest.mkdir(parents=True)
    for f in files:
        shutil.move(str(f), str(dest / f.name))
    return dest


def _csv_upto(path: Path, env_steps: int) -> str | None:
    if not path.is_file():
        return None
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        fields = reader.fieldnames or []
        rows = []
        for r in reader:
            try:
                if float(r.get("env_steps", "inf")) <= env_steps:
                    rows.append(r)
            except ValueError:
                continue
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue()


def best_eval(rows: list[dict]) -> dict | None:
    """The evaluation with the highest success, then completion, then the later one."""
    if not rows:
        return None
    return max(rows, key=lambda r: (float(r.get("success_rate", 0)), float(r.get("completion_rate", 0)),
                                    float(r["env_steps"])))


def export_cell(cell: Cell, layout: Layout, session: dict | None = None) -> Path | None:
    """Copy the run's small files to the cell's results folder; None if the run has no checkpoint."""
    run, res = layout.run_dir(cell), layout.results_dir(cell)
    st = checkpoint_state(run)
    if st is None:
        return None
    upto = int(st["counters"]["env_steps"])
    for name in CSV_FILES:
        text = _csv_upto(run / name, upto)
        if text is not None:
            atomic_write_text(res / name, text)
    for name in JSON_FILES:
        if (run / name).is_file():
            atomic_write_text(res / name, (run / name).read_text())
    curve = read_curve(res / EVAL_CSV)
    old = {}
    if (res / "cell.json").is_file():
        try:
            old = json.loads((res / "cell.json").read_text())
        except ValueError:
            old = {}
    sessions = list(old.get("sessions", []))
    if session:
        sessions.append(session)
    best = best_eval(curve)
    info = {"grid": cell.grid, "cell": cell.id, "algo": cell.algo, "scenario": cell.scenario, "seed": cell.seed,
            "budget_env_steps": cell.env_steps, "env_steps": upto,
            "last_eval_env_steps": int(curve[-1]["env_steps"]) if curve else None,
            "done": bool(curve) and curve[-1]["env_steps"] >= cell.env_steps,
            "best_eval": best, "exported": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "sessions": sessions}
    atomic_write_json(res / "cell.json", info)
    return res
