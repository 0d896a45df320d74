"""``emts figures``: the paper's comparison figure (Fig. 4) regenerated from logged runs.

Input: run directories (or folders containing them) written by ``emts train``; each holds
``run_info.json`` (its config: algorithm and scenario) and an evaluation log CSV with the
columns ``env_steps``, ``success_rate`` and ``completion_rate``. Output: one PNG with a
column per scenario and a row per metric, one curve per algorithm (mean over seeds, shaded
min–max), and a Markdown/JSON table of peak and final values.
"""

from __future__ import annotations

import csv
import json
from collections import defaultdict
from pathlib import Path
from typing import NamedTuple

import numpy as np

from emts.errors import UserError

EVAL_CSV_NAMES = ("eval.csv", "evaluation.csv")
SCENARIO_ORDER = ("intersection", "highway", "roundabout")  # the paper's column order
ALGO_ORDER = ("emts", "muzero", "smz-discrete", "smz-continuous", "efficient-imitate")
METRICS = (("success_rate", "success rate"), ("completion_rate", "completion rate"))


class Curve(NamedTuple):
    algo: str
    scenario: str
    run: str
    env_steps: np.ndarray  # [E] int
    values: dict  # metric -> [E] float


def _find_runs(paths: list[str]) -> list[Path]:
    runs = []
    for p in map(Path, paths):
        if not p.exists():
            raise UserError(f"run directory not found: {p}")
        if (p / "run_info.json").is_file():
            runs.append(p)
        else:
            runs.extend(sorted(q.parent for q in p.rglob("run_info.json")))
    if not runs:
        raise UserError(f"no runs (folders with run_info.json) under {', '.join(paths)}")
    return runs


def _run_identity(run: Path) -> tuple[str, str]:
    try:
        info = json.loads((run / "run_info.json").read_text())
    except (OSError, json.JSONDecodeError):
        raise UserError(f"{run / 'run_info.json'} is unreadable or not JSON") from None
    cfg = info.get("config") or {}
    algo = cfg.get("algo") or info.get("algo") or "unknown"
    scenario = (cfg.get("env") or {}).get("scenario") or cfg.get("scenario") or info.get("scenario") or "unknown"
    return str(algo), str(scenario)


def load_curve(run: Path) -> Curve | None:
    path = next((run / n for n in EVAL_CSV_NAMES if (run / n).is_file()), None)
    if path is None:
        return None
    algo, scenario = _run_identity(run)
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    needed = {"env_steps", *(m for m, _ in METRICS)}
    if rows and not needed <= set(rows[0]):
        raise UserError(f"{path} lacks the columns {sorted(needed - set(rows[0]))}")
    try:
        steps = np.array([int(float(r["env_steps"])) for r in rows], dtype=np.int64)
        values = {m: np.array([float(r[m]) for r in rows]) for m, _ in METRICS}
    except ValueError:
        raise UserError(f"{path} has a non-numeric value; is it an emts evaluation log?") from None
    return Curve(algo, scenario, str(run), steps, values)


def _aggregate(curves: list[Curve], metric: str, grid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Interpolate each seed's curve on ``grid`` (only inside its own range) -> mean/min/max."""
    ys = []
    for c in curves:
        y = np.interp(grid, c.env_steps, c.values[metric], left=np.nan, right=np.nan)
        ys.append(y)
    ys = np.array(ys)
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            return np.nanmean(ys, 0), np.nanmin(ys, 0), np.nanmax(ys, 0)


def comparison_figure(curves: list[Curve], out_png: Path, title: str | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from emts.utils.io import atomic_path

    scenarios = [s for s in SCENARIO_ORDER if any(c.scenario == s for c in curves)]
    scenarios += sorted({c.scenario for c in curves} - set(scenarios))
    algos = [a for a in ALGO_ORDER if any(c.algo == a for c in curves)]
    algos += sorted({c.algo for c in curves} - set(algos))
    colors = dict(zip(algos, plt.rcParams["axes.prop_cycle"].by_key()["color"] * 3))
    fig, axes = plt.subplots(len(METRICS), len(scenarios), figsize=(4.2 * len(scenarios), 3.2 * len(METRICS)),
                             squeeze=False, sharex="col")
    for j, scenario in enumerate(scenarios):
        for i, (metric, label) in enumerate(METRICS):
            ax = axes[i][j]
            for algo in algos:
                group = [c for c in curves if c.scenario == scenario and c.algo == algo and len(c.env_steps)]
                if not group:
                    continue
                grid = np.unique(np.concatenate([c.env_steps for c in group]))
                mean, lo, hi = _aggregate(group, metric, grid)
                ax.plot(grid, mean, label=f"{algo} ({len(group)})" if i == 0 and j == 0 else algo, color=colors[algo])
                if len(group) > 1:
                    ax.fill_between(grid, lo, hi, color=colors[algo], alpha=0.2)
            ax.set_ylim(-0.03, 1.03)
            ax.grid(alpha=0.3)
            if i == 0:
                ax.set_title(scenario)
            if j == 0:
                ax.set_ylabel(label)
            if i == len(METRICS) - 1:
                ax.set_xlabel("environment steps")
    handles, labels = axes[0][0].get_legend_handles_labels()
    by_label = {}
    for ax in axes.flat:
        for h, l in zip(*ax.get_legend_handles_labels()):
            by_label.setdefault(l.split(" (")[0], h)
    ncol = max(1, min(len(by_label), 2 * len(scenarios)))  # a narrow figure wraps the legend
    rows = -(-len(by_label) // ncol)
    fig.legend(list(by_label.values()), list(by_label.keys()), loc="lower center", ncol=ncol, frameon=False)
    if title:
        fig.suptitle(title, fontsize=10 if len(scenarios) == 1 else 12)
    fig.tight_layout(rect=(0, 0.035 + 0.035 * rows, 1, 1))
    with atomic_path(out_png) as tmp:
        fig.savefig(tmp, dpi=120, format="png", bbox_inches="tight")  # never clip a long title
    plt.close(fig)


def summary_table(curves: list[Curve]) -> list[dict]:
    groups = defaultdict(list)
    for c in curves:
        if len(c.env_steps):
            groups[(c.scenario, c.algo)].append(c)
    rows = []
    for (scenario, algo), group in sorted(groups.items()):
        rows.append({
            "scenario": scenario, "algo": algo, "runs": len(group),
            "max_env_steps": int(max(c.env_steps.max() for c in group)),
            "peak_success_rate": float(np.mean([c.values["success_rate"].max() for c in group])),
            "final_success_rate": float(np.mean([c.values["success_rate"][-1] for c in group])),
            "peak_completion_rate": float(np.mean([c.values["completion_rate"].max() for c in group])),
            "final_completion_rate": float(np.mean([c.values["completion_rate"][-1] for c in group])),
        })
    return rows


def cmd_figures(args) -> int:
    from emts.utils.io import atomic_write_json, atomic_write_text

    curves = [c for c in (load_curve(r) for r in _find_runs(args.runs)) if c is not None]
    if not curves:
        raise UserError("none of the runs has an evaluation log yet (eval.csv); train longer or check the paths")
    out = Path(args.out)
    comparison_figure(curves, out / "comparison.png", args.title)
    rows = summary_table(curves)
    lines = ["| scenario | algorithm | runs | env steps | peak success | final success | peak completion | final completion |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    lines += [f"| {r['scenario']} | {r['algo']} | {r['runs']} | {r['max_env_steps']} | {r['peak_success_rate']:.2f} | "
              f"{r['final_success_rate']:.2f} | {r['peak_completion_rate']:.2f} | {r['final_completion_rate']:.2f} |" for r in rows]
    atomic_write_text(out / "comparison.md", "\n".join(lines) + "\n")
    atomic_write_json(out / "comparison.json", rows)
    print("\n".join(lines))
    print(f"\nwrote {out / 'comparison.png'}")
    return 0


def register(sub) -> None:
    p = sub.add_parser("figures", help="regenerate the paper's comparison figure from logged runs",
                       description="Success and completion rate vs environment steps, per scenario and algorithm.")
    p.add_argument("runs", nargs="+", help="run directories, or folders that contain them")
    p.add_argument("--out", default="docs/figures", help="output folder for comparison.png/.md/.json")
    p.add_argument("--title", default=None)
    p.set_defaults(func=cmd_figures)
