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


TRAIN_FIELDS = ("env_steps", "decisions", "episodes", "learner_steps", "wall_s", "env_steps_per_s", "replay_decisions",
                "loss_total", "loss_value", "loss_reward", "loss_policy", "entropy", "loss_consistency",
                "train_return", "train_success", "train_completion", "gamma", "alpha", "temperature", "replay_ratio",
                "policy_lag", "policy_lag_max", "actor_restarts")
RUN_LOGS = ("train.csv", "eval.csv", "eval_episodes.csv")


class RunLogs:
    """A run's logs: train.csv, eval.csv, eval_episodes.csv, TensorBoard (OUT/tb), the curve PNG
    and, if asked, a copy of the curve elsewhere (``log.export_curve``)."""

    def __init__(self, run_dir: Path, tensorboard: bool, export_curve: str = "", title: str = ""):
        self.run_dir = Path(run_dir)
        self.train = CsvLog(self.run_dir / "train.csv", TRAIN_FIELDS)
        self.eval = CsvLog(self.run_dir / "eval.csv", EVAL_FIELDS)
        self.eval_episodes = CsvLog(self.run_dir / "eval_episodes.csv", EVAL_EPISODE_FIELDS)
        self.tensorboard, self.export_curve, self.title = tensorboard, export_curve, title
        self.tb: TensorBoard | None = None

    @staticmethod
    def remove(run_dir: Path) -> None:
        """Delete a previous start's logs (a run starting from scratch)."""
        for name in RUN_LOGS:
            (Path(run_dir) / name).unlink(missing_ok=True)

    def open(self, env_steps: int, evaluated: bool) -> None:
        """Start a session at ``env_steps``: drop rows the previous session wrote after its last
        checkpoint (``evaluated``: whether that checkpoint had an evaluation), open TensorBoard."""
        self.train.truncate_after(env_steps)
        self.eval.truncate_after(env_steps if evaluated else -1)
        self.eval_episodes.truncate_after(env_steps if evaluated else -1)
        self.tb = TensorBoard(self.run_dir / "tb" if self.tensorboard else None, purge_step=env_steps or None)

    def train_row(self, row: dict[str, Any], env_steps: int) -> None:
        self.train.append(row)
        self.tb.scalars("train", row, env_steps)

    def eval_row(self, row: dict[str, Any], episodes: list[dict[str, Any]], env_steps: int) -> None:
        """An evaluation's summary row and its episodes (in seed order); redraws the curve."""
        self.eval_episodes.extend({"env_steps": env_steps, **ep} for ep in sorted(episodes, key=lambda e: e["seed"]))
        self.eval.append(row)
        self.tb.scalars("eval", row, env_steps)
        self.tb.flush()
        plot_learning_curve(self.run_dir / "eval.csv", self.run_dir / "curve.png", self.title)
        if self.export_curve:
            self._export_curve(Path(self.export_curve))

    def _export_curve(self, prefix: Path) -> None:
        for src, suffix in ((self.run_dir / "eval.csv", ".csv"), (self.run_dir / "curve.png", ".png")):
            if src.is_file():
                with atomic_path(prefix.with_name(prefix.name + suffix)) as tmp:
                    tmp.write_bytes(src.read_bytes())
                    tmp.chmod(0o644)  # mkstemp makes 0600 files; these are meant to be shared

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()
            self.tb = None
