"""Run logs: CSV files (train.csv, eval.csv), TensorBoard events, the learning-curve PNG."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any, Iterable, Sequence

from emts.utils.io import atomic_path

EVAL_FIELDS = ("env_steps", "decisions", "learner_steps", "wall_s", "episodes", "success_rate", "completion_rate",
               "crash_rate", "out_of_road_rate", "timeout_rate", "mean_return", "mean_episode_steps", "gamma", "alpha")
# one row per greedy evaluation episode (eval_episodes.csv): which held-out seeds succeed, and how each ends
EVAL_EPISODE_FIELDS = ("env_steps", "seed", "success", "route_completion", "crash", "out_of_road", "timeout", "return",
                       "steps", "failed")


class CsvLog:
    """Append-only CSV with a fixed header; ``truncate_after(env_steps)`` drops rows a resumed run redoes."""

    def __init__(self, path: Path, fields: Sequence[str]):
        self.path = Path(path)
        self.fields = list(fields)

    def append(self, row: dict[str, Any]) -> None:
        self.extend([row])

    def extend(self, rows: Iterable[dict[str, Any]]) -> None:
        """Append rows in one open of the file."""
        new = not self.path.is_file()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with self.path.open("a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=self.fields, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerows({k: _fmt(row.get(k, "")) for k in self.fields} for row in rows)
            f.flush()

    def rows(self) -> list[dict[str, str]]:
        if not self.path.is_file():
            return []
        with self.path.open(newline="") as f:
            return list(csv.DictReader(f))

    def truncate_after(self, env_steps: int) -> None:
        rows = [r for r in self.rows() if _num(r.get("env_steps")) <= env_steps]
        if not self.path.is_file():
            return
        with atomic_path(self.path) as tmp:
            with tmp.open("w", newline="") as f:
                w = csv.DictWriter(f, fieldnames=self.fields, extrasaction="ignore")
                w.writeheader()
                w.writerows(rows)


def _fmt(v: Any) -> Any:
    return f"{v:.6g}" if isinstance(v, float) else v


def _num(v: Any) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return float("inf")


class TensorBoard:
    """Thin optional wrapper (no-op when disabled); ``purge_step`` drops events a resumed run redoes."""

    def __init__(self, log_dir: Path | None, purge_step: int | None = None):
        self.writer = None
        if log_dir is not None:
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(str(log_dir), purge_step=purge_step)

    def scalars(self, prefix: str, values: dict[str, Any], step: int) -> None:
        if self.writer is None:
            return
        for k, v in values.items():
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                self.writer.add_scalar(f"{prefix}/{k}", float(v), step)

    def flush(self) -> None:
        if self.writer is not None:
            self.writer.flush()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def plot_learning_curve(eval_csv: Path, png: Path, title: str = "") -> Path | None:
    """Success rate, completion rate and mean return vs environment steps (from eval.csv)."""
    rows = CsvLog(eval_csv, EVAL_FIELDS).rows()
    if not rows:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = [float(r["env_steps"]) for r in rows]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.6))
    ax1.plot(x, [float(r["success_rate"]) for r in rows], "o-", label="success rate")
    ax1.plot(x, [float(r["completion_rate"]) for r in rows], "s-", label="route completion")
    ax1.set_ylim(-0.05, 1.05)
    ax1.set_xlabel("environment steps")
    ax1.set_title("greedy evaluation, held-out seeds")
    ax1.legend(loc="lower right")
    ax1.grid(alpha=0.3)
    ax2.plot(x, [float(r["mean_return"]) for r in rows], "o-", color="C2")
    ax2.set_xlabel("environment steps")
    ax2.set_title("mean episode return")
    ax2.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    with atomic_path(png) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return png
