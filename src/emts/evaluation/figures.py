"""``emts figures``: the paper's comparison figure (Fig. 4) regenerated from logged runs.

Input: run directories (or folders containing them) written by ``emts train``, or an
experiment's committed results (``results/<grid>/``, written by ``emts experiment run``); each
holds ``run_info.json`` (its config: algorithm and scenario) and an evaluation log CSV with the
columns ``env_steps``, ``success_rate`` and ``completion_rate``. Output: one PNG with a column
per scenario and a row per metric, one curve per algorithm (the mean over seeds, shaded from the
lowest to the highest seed: min-max, not a confidence interval -- with 1-3 seeds there is too
little for one), and a Markdown/JSON table of peak and final values.

Reference drivers (the experts and the encoders driving alone, on the same evaluation seeds) go
beside the table when their evaluations are given: ``emts evaluate --out DIR`` files
(``evaluation.json``), lists of such summaries (``emts report``'s ``report.json``), or the
``references.json`` files ``emts experiment references`` writes into the results folder (picked
up automatically).
"""

from __future__ import annotations

import csv
import json
from collections import defaultdict
from pathlib import Path
from typing import NamedTuple

import numpy as np

from emts.errors import UserError
from emts.experiments.export import SUPERSEDED_DIR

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
            # a grid cell's superseded/ holds an earlier run of the same seed whose checkpoints were lost
            runs.extend(sorted(q.parent for q in p.rglob("run_info.json")
                               if SUPERSEDED_DIR not in q.relative_to(p).parts))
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
    # a TrainConfig's own `scenario` names it (its env.scenario keeps the default); an EnvConfig has only that one
    scenario = cfg.get("scenario") or (cfg.get("env") or {}).get("scenario") or info.get("scenario") or "unknown"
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


def _same_schedule(curves: list[Curve]) -> bool:
    """Do the seeds evaluate at the same points (up to the few steps a decision overshoots)?"""
    longest = max(curves, key=lambda c: len(c.env_steps)).env_steps
    if len(longest) < 2:
        return True
    tol = 0.25 * float(np.median(np.diff(longest)))
    for k in range(len(longest)):
        pts = [int(c.env_steps[k]) for c in curves if len(c.env_steps) > k]
        if max(pts) - min(pts) > tol:
            return False
    return True


def series(curves: list[Curve], metric: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(env steps, mean, min, max) over seeds. Seeds on one evaluation schedule (a grid's cells) are
    matched evaluation by evaluation, so a run that stops a few steps later does not make the
    curve's last point one seed's; other runs are interpolated on the union of their steps."""
    if not _same_schedule(curves):
        grid = np.unique(np.concatenate([c.env_steps for c in curves]))
        return (grid, *_aggregate(curves, metric, grid))
    n = max(len(c.env_steps) for c in curves)
    x, mean, lo, hi = (np.zeros(n) for _ in range(4))
    for k in range(n):
        have = [c for c in curves if len(c.env_steps) > k]
        v = np.array([c.values[metric][k] for c in have])
        x[k] = np.mean([c.env_steps[k] for c in have])
        mean[k], lo[k], hi[k] = v.mean(), v.min(), v.max()
    return x, mean, lo, hi


class Reference(NamedTuple):
    """A driver evaluated alone (an expert, an encoder) on a scenario's evaluation seeds."""

    scenario: str
    policy: str
    episodes: int
    success_rate: float
    completion_rate: float
    source: str
    evaluation: str = ""  # "" on the cells' evaluation seeds; else the grid's final evaluation (e.g. heldout_maps)
    maps: str = ""  # the map set of those seeds (paper, heldout), where known
    crash_rate: float | None = None  # the episode outcomes besides success, where the file has them
    out_of_road_rate: float | None = None
    timeout_rate: float | None = None


BAND = "min-max over seeds"


def _reference_rows(obj, path: Path) -> list[dict]:
    if isinstance(obj, dict) and isinstance(obj.get("summary"), dict):  # emts evaluate --out
        return [obj["summary"]]
    if isinstance(obj, dict) and isinstance(obj.get("references"), list):  # emts experiment references
        return obj["references"]
    if isinstance(obj, dict) and isinstance(obj.get("rows"), list):  # emts report
        return obj["rows"]
    if isinstance(obj, list) and all(isinstance(r, dict) for r in obj):  # a list of evaluation summaries
        return obj
    raise UserError(f"reference file {path} is neither an `emts evaluate` evaluation.json nor a list of "
                    "evaluation summaries")


def _optional_rate(row: dict, key: str) -> float | None:
    return None if row.get(key) is None else float(row[key])


def load_references(paths: list[str]) -> list[Reference]:
    """Reference drivers from JSON files (or folders searched for evaluation.json / references.json)."""
    files: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            files += sorted(p.rglob("evaluation.json")) + sorted(p.rglob("references.json"))
        elif p.is_file():
            files.append(p)
        else:
            raise UserError(f"reference file not found: {p}")
    out = []
    for f in files:
        try:
            obj = json.loads(f.read_text())
        except (OSError, ValueError):
            raise UserError(f"reference file {f} is unreadable or not JSON") from None
        out += references_from_rows(_reference_rows(obj, f), str(f))
    return out


def references_from_rows(rows: list[dict], source: str) -> list[Reference]:
    """Evaluation summaries (dicts with scenario, policy and the outcome rates) as references."""
    out = []
    for r in rows:
        try:
            out.append(Reference(str(r["scenario"]), str(r["policy"]), int(r.get("episodes", 0)),
                                 float(r["success_rate"]), float(r["completion_rate"]), source,
                                 str(r.get("evaluation", "")), str(r.get("maps", "")),
                                 *(_optional_rate(r, k) for k in ("crash_rate", "out_of_road_rate", "timeout_rate"))))
        except (KeyError, TypeError, ValueError):
            raise UserError(f"reference file {source}: each summary needs scenario, policy, success_rate and "
                            "completion_rate") from None
    return out


def _order(names, preferred) -> list[str]:
    names = set(names)
    return [n for n in preferred if n in names] + sorted(names - set(preferred))


def comparison_figure(curves: list[Curve], out_png: Path, title: str | None = None,
                      references: list[Reference] = (), scenarios: set[str] | None = None) -> None:
    """``scenarios``: the columns (default: the curves' scenarios); a column without curves shows
    only its best driver alone."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter, MaxNLocator

    from emts.utils.io import atomic_path

    scenarios = _order(scenarios or {c.scenario for c in curves}, SCENARIO_ORDER)
    algos = _order({c.algo for c in curves}, ALGO_ORDER)
    colors = dict(zip(algos, plt.rcParams["axes.prop_cycle"].by_key()["color"] * 3))
    steps_max = max((float(c.env_steps.max()) for c in curves if len(c.env_steps)), default=0.0)
    fig, axes = plt.subplots(len(METRICS), len(scenarios), figsize=(4.2 * len(scenarios), 3.2 * len(METRICS)),
                             squeeze=False, sharex="col")
    for j, scenario in enumerate(scenarios):
        refs = [r for r in references if r.scenario == scenario and not r.evaluation]  # the curves' seeds only
        best_ref = max(refs, key=lambda r: (r.success_rate, r.completion_rate)) if refs else None
        for i, (metric, label) in enumerate(METRICS):
            ax = axes[i][j]
            for algo in algos:
                group = [c for c in curves if c.scenario == scenario and c.algo == algo and len(c.env_steps)]
                if not group:
                    continue
                grid, mean, lo, hi = series(group, metric)
                ax.plot(grid, mean, label=f"{algo} ({len(group)})", color=colors[algo])
                if len(group) > 1:
                    ax.fill_between(grid, lo, hi, color=colors[algo], alpha=0.2)
            if best_ref is not None:
                ax.axhline(getattr(best_ref, metric), color="0.4", ls="--", lw=1,
                           label=f"best driver alone ({best_ref.policy})")
            ax.set_ylim(-0.03, 1.03)
            if not any(c.scenario == scenario and len(c.env_steps) for c in curves) and steps_max:
                ax.set_xlim(0, steps_max)  # a column without curves yet: the other columns' range
            ax.grid(alpha=0.3)
            if i == 0:
                ax.set_title(scenario)
            if j == 0:
                ax.set_ylabel(label)
            if i == len(METRICS) - 1:
                ax.set_xlabel("environment steps")
                ax.xaxis.set_major_locator(MaxNLocator(5))
                ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: f"{x / 1000:g} k" if x else "0"))
    by_label: dict = {}
    for ax in axes.flat:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            key = lab.split(" (")[0] if not lab.startswith("best driver") else "best driver alone (dashed)"
            by_label.setdefault(key, (h, lab))
    labels = [k if k.startswith("best driver") else _seeds_label(k, curves) for k in by_label]
    ncol = max(1, min(len(by_label), 2 * len(scenarios)))  # a narrow figure wraps the legend
    rows = -(-len(by_label) // ncol) + 1
    fig.legend([h for h, _ in by_label.values()], labels, loc="lower center", ncol=ncol, frameon=False,
               title=f"mean over seeds (number of seeds); band: {BAND}", title_fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10 if len(scenarios) == 1 else 12)
    fig.tight_layout(rect=(0, 0.035 + 0.035 * rows, 1, 1))
    with atomic_path(out_png) as tmp:
        fig.savefig(tmp, dpi=120, format="png", bbox_inches="tight")  # never clip a long title
    plt.close(fig)


def _seeds_label(algo: str, curves: list[Curve]) -> str:
    counts = sorted({sum(1 for c in curves if c.algo == algo and c.scenario == s)
                     for s in {c.scenario for c in curves if c.algo == algo}})
    return f"{algo} ({'/'.join(map(str, counts))})"


def summary_table(curves: list[Curve], references: list[Reference] = ()) -> list[dict]:
    """Per scenario and algorithm: the mean over seeds of each seed's peak and final value (and
    their min-max); then the reference drivers' single evaluations."""
    groups = defaultdict(list)
    for c in curves:
        if len(c.env_steps):
            groups[(c.scenario, c.algo)].append(c)
    rows = []
    def rank(name: str, order: tuple[str, ...]) -> int:
        return order.index(name) if name in order else len(order)

    for (scenario, algo) in sorted(groups, key=lambda k: (rank(k[0], SCENARIO_ORDER), k[0], rank(k[1], ALGO_ORDER), k[1])):
        group = groups[(scenario, algo)]
        row = {"kind": "algorithm", "scenario": scenario, "algo": algo, "runs": len(group), "band": BAND,
               "max_env_steps": int(max(c.env_steps.max() for c in group)),
               "min_env_steps": int(min(c.env_steps.max() for c in group))}
        for metric in ("success_rate", "completion_rate"):
            for what, fn in (("peak", lambda v: v.max()), ("final", lambda v: v[-1])):
                vals = [float(fn(c.values[metric])) for c in group]
                row[f"{what}_{metric}"] = float(np.mean(vals))
                row[f"{what}_{metric}_range"] = [min(vals), max(vals)]
        rows.append(row)
    for r in sorted(references, key=lambda r: (r.scenario, r.evaluation, r.policy)):
        rows.append({"kind": "reference", "scenario": r.scenario, "algo": r.policy, "runs": 1, "episodes": r.episodes,
                     "evaluation": r.evaluation, "maps": r.maps,
                     "peak_success_rate": r.success_rate, "final_success_rate": r.success_rate,
                     "peak_completion_rate": r.completion_rate, "final_completion_rate": r.completion_rate,
                     "crash_rate": r.crash_rate, "out_of_road_rate": r.out_of_road_rate,
                     "timeout_rate": r.timeout_rate, "source": r.source})
    return rows


def _rng(row: dict, key: str) -> str:
    lo, hi = row.get(f"{key}_range", (None, None))
    v = f"{row[key]:.2f}"
    return v + (f" ({lo:.2f}-{hi:.2f})" if row.get("runs", 1) > 1 and lo is not None else "")


def load_final_evaluations(runs: list[Path]) -> list[dict]:
    """Per scenario, algorithm and final evaluation (``final_<name>.json`` of `emts experiment run`:
    the last network on other envs, e.g. held-out maps): mean success and completion over seeds."""
    groups: dict = defaultdict(list)
    for run in runs:
        finals = sorted(run.glob("final_*.json"))
        if not finals:
            continue
        algo, scenario = _run_identity(run)
        for f in finals:
            try:
                d = json.loads(f.read_text())
                groups[(scenario, algo, str(d["name"]))].append(d["summary"])
            except (OSError, ValueError, KeyError):
                raise UserError(f"{f} is not a final evaluation of `emts experiment run`") from None
    rows = []
    for (scenario, algo, name), sums in sorted(groups.items()):
        rows.append({"kind": "final_evaluation", "scenario": scenario, "algo": algo, "evaluation": name,
                     "runs": len(sums), "episodes": int(sum(x.get("episodes", 0) for x in sums)),
                     "success_rate": float(np.mean([x["success_rate"] for x in sums])),
                     "completion_rate": float(np.mean([x["completion_rate"] for x in sums])),
                     "success_rate_range": [float(min(x["success_rate"] for x in sums)),
                                            float(max(x["success_rate"] for x in sums))]})
    return rows


def markdown_table(rows: list[dict]) -> str:
    lines = ["| scenario | algorithm | seeds | env steps | peak success | final success | peak completion | "
             "final completion |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in (r for r in rows if r.get("kind", "algorithm") == "algorithm"):
        steps = (f"{r['max_env_steps']}" if r["min_env_steps"] == r["max_env_steps"]
                 else f"{r['min_env_steps']}-{r['max_env_steps']}")
        lines.append(f"| {r['scenario']} | {r['algo']} | {r['runs']} | {steps} | {_rng(r, 'peak_success_rate')} | "
                     f"{_rng(r, 'final_success_rate')} | {_rng(r, 'peak_completion_rate')} | "
                     f"{_rng(r, 'final_completion_rate')} |")
    lines += ["", f"Peak and final: the mean over seeds of each seed's best and last evaluation; in brackets "
                  f"the lowest and highest seed ({BAND})."]
    finals = [r for r in rows if r.get("kind") == "final_evaluation"]
    if finals:
        lines += ["", "The last network of each seed, evaluated once more (final evaluations of the grid, e.g. on "
                      "maps never trained on):", "",
                  "| scenario | algorithm | evaluation | seeds | episodes | success | completion |",
                  "| --- | --- | --- | --- | --- | --- | --- |"]
        lines += [f"| {r['scenario']} | {r['algo']} | {r['evaluation']} | {r['runs']} | {r['episodes']} | "
                  f"{_rng(r, 'success_rate')} | "
                  f"{r['completion_rate']:.2f} |" for r in finals]
    refs = [r for r in rows if r.get("kind") == "reference"]
    if refs:
        lines += ["", "Drivers alone (experts and encoders, no search, no learning) on the cells' evaluation seeds "
                      "and on the final evaluations' envs:", "",
                  "| scenario | driver | evaluation | maps | episodes | success | completion | crash | out of road "
                  "| timeout |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        lines += [f"| {r['scenario']} | {r['algo']} | {r.get('evaluation') or 'curves'} | {r.get('maps') or '-'} | "
                  f"{r['episodes']} | {r['final_success_rate']:.2f} | {r['final_completion_rate']:.2f} | "
                  + " | ".join("-" if r.get(k) is None else f"{r[k]:.2f}"
                               for k in ("crash_rate", "out_of_road_rate", "timeout_rate")) + " |" for r in refs]
    return "\n".join(lines)


DRIVER_ORDER = ("expert-normal", "expert-aggressive", "expert-cruise", "follower", "idm", "expert-ppo", "random", "constant")
MAPS_ORDER = ("paper", "heldout")


def drivers_matrix(references: list[Reference]) -> str:
    """The drivers alone as one Markdown matrix: a row per driver, a column per (scenario, map set),
    each cell ``success / completion / crash / out of road / timeout``."""
    from emts.experiments.references import policy_label

    def rank(name: str, order: tuple[str, ...]) -> tuple[int, str]:
        return (order.index(name) if name in order else len(order), name)

    cells = {(policy_label(r.policy), r.scenario, r.maps or "-"): r for r in references}
    columns = sorted({(s, m) for _, s, m in cells}, key=lambda c: (rank(c[0], SCENARIO_ORDER), rank(c[1], MAPS_ORDER)))
    drivers = sorted({d for d, _, _ in cells}, key=lambda d: rank(d, DRIVER_ORDER))
    names = {"paper": "paper maps", "heldout": "held-out maps", "-": "maps ?"}

    def cell(r: Reference | None) -> str:
        if r is None:
            return "–"
        rest = ["–" if v is None else f"{v:.2f}" for v in (r.crash_rate, r.out_of_road_rate, r.timeout_rate)]
        return " / ".join([f"**{r.success_rate:.2f}**", f"{r.completion_rate:.2f}", *rest])

    lines = ["| driver | " + " | ".join(f"{s}: {names.get(m, m)}" for s, m in columns) + " |",
             "| --- |" + " --- |" * len(columns)]
    lines += [f"| {d} | " + " | ".join(cell(cells.get((d, s, m))) for s, m in columns) + " |" for d in drivers]
    episodes = sorted({r.episodes for r in references})
    lines += ["", "Each cell: **success** / completion / crash / out of road / timeout, "
                  f"{'/'.join(map(str, episodes))} episodes; –: not driven."]
    return "\n".join(lines)


def cmd_figures(args) -> int:
    from emts.utils.io import atomic_write_json, atomic_write_text

    runs = _find_runs(args.runs)
    curves = [c for c in (load_curve(r) for r in runs) if c is not None]
    if not curves:
        raise UserError("none of the runs has an evaluation log yet (eval.csv); train longer or check the paths")
    # references.json files inside the inputs (emts experiment references) join the ones given
    found = [str(f) for p in map(Path, args.runs) if p.is_dir() for f in sorted(p.rglob("references.json"))]
    # a scenario of the inputs is a column even before any of its cells has a curve (a grid's
    # references.json says the grid has it); --reference files only join the curves' scenarios
    inside = load_references(found)
    scenarios = {c.scenario for c in curves} | {r.scenario for r in inside}
    references = [r for r in load_references(list(args.reference or ())) + inside if r.scenario in scenarios]
    out = Path(args.out)
    comparison_figure(curves, out / "comparison.png", args.title, references, scenarios)
    rows = summary_table(curves, references)
    rows[len(rows) - len(references):len(rows) - len(references)] = load_final_evaluations(runs)
    text = markdown_table(rows)
    atomic_write_text(out / "comparison.md", text + "\n")
    atomic_write_json(out / "comparison.json", rows)
    if references:
        atomic_write_text(out / "drivers.md", drivers_matrix(references) + "\n")
    print(text)
    print(f"\nwrote {out / 'comparison.png'}")
    return 0


def register(sub) -> None:
    p = sub.add_parser("figures", help="regenerate the paper's comparison figure from logged runs",
                       description="Success and completion rate vs environment steps, per scenario and algorithm "
                                   f"(mean over seeds, band {BAND}), and a table of peak and final values.")
    p.add_argument("runs", nargs="+", help="run directories, or folders that contain them (e.g. results/paper)")
    p.add_argument("--out", default="docs/figures", help="output folder for comparison.png/.md/.json")
    p.add_argument("--title", default=None)
    p.add_argument("--reference", action="append", metavar="JSON",
                   help="drivers evaluated alone on the same seeds (an `emts evaluate --out` evaluation.json, a "
                        "report.json, or a folder of them); repeatable; references.json files under the inputs "
                        "are read too")
    p.set_defaults(func=cmd_figures)
