"""The training demo behind ``make run``: ``run_demo(out_dir)``.

A short but real EMTS training on the highway with light traffic (``configs/demo.yaml``, about
7 minutes on a 2-core machine): self-play in worker processes, learner, periodic greedy
evaluation, then a final greedy evaluation of the trained run on held-out seeds (``emts evaluate`` machinery),
the learning-curve PNG and a short Markdown report (``OUT/report.md``).
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

from emts.config import from_dict

FINAL_EPISODES = 10


def repo_demo_yaml() -> Path:
    return Path(__file__).resolve().parents[3] / "configs" / "demo.yaml"


def demo_config(path: str | Path | None = None, **overrides):
    """The demo's TrainConfig: ``path`` (default configs/demo.yaml, or the base ``demo`` it names
    when the repository's configs/ is not next to the package, e.g. an installed wheel) read as
    ``emts train --config`` reads it, plus ``overrides``."""
    from emts.training.config import TrainConfig
    from emts.training.presets import DEMO_CONFIG, merge, read_config_file, with_presets

    p = Path(path) if path else repo_demo_yaml()
    data = read_config_file(p) if p.is_file() else DEMO_CONFIG
    return from_dict(TrainConfig, merge(with_presets(data), overrides))


def run_demo(out_dir: str | Path = "runs/demo", config_path: str | Path | None = None, final_episodes: int = FINAL_EPISODES,
             **overrides) -> dict:
    """Train (fresh), evaluate greedily, write ``report.md``; returns the final evaluation summary."""
    from emts.evaluation.evaluate import EvalRequest, evaluate
    from emts.training.build import env_config
    from emts.training.trainer import train
    from emts.utils.io import atomic_write_json, atomic_write_text

    out = Path(out_dir)
    cfg = demo_config(config_path, **overrides)
    run = out / "train"
    if (run / "config.json").is_file():  # a previous demo's run: start again
        shutil.rmtree(run)
    t0 = time.perf_counter()
    res = train(cfg, run)
    t_train = time.perf_counter() - t0
    t1 = time.perf_counter()
    summary, episodes = evaluate(EvalRequest(env_config(cfg), str(run), final_episodes, seed=0,
                                             workers=min(cfg.eval.workers, final_episodes)))
    t_eval = time.perf_counter() - t1
    atomic_write_json(out / "final_evaluation.json", {"summary": summary, "episodes": [e._asdict() for e in episodes]})
    atomic_write_text(out / "report.md", _report(cfg, res, summary, t_train, t_eval, run))
    shutil.copyfile(run / "curve.png", out / "curve.png")
    print((out / "report.md").read_text())
    return summary


def _report(cfg, res, summary: dict, t_train: float, t_eval: float, run: Path) -> str:
    info = json.loads((run / "run_info.json").read_text())
    comps = info.get("components", {})
    c = res.counters
    lines = [
        f"# EMTS training demo: {cfg.scenario}",
        "",
        f"{c.env_steps} environment steps ({c.decisions} skill decisions, {c.episodes} episodes) of self-play with "
        f"{cfg.selfplay.workers} MetaDrive workers, {c.learner_steps} learner updates of batch {cfg.learner.batch_size}, "
        f"in {t_train / 60:.1f} min; search: {cfg.search.num_simulations} simulations, K = {cfg.search.num_samples} "
        f"sampled skills; skill decoder: {comps.get('decoder')}, experts: {comps.get('experts')}.",
        "",
        "## Greedy evaluation during training (held-out seeds)",
        "",
        "| env steps | episodes | success | completion | crash | out of road | timeout | mean return |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for e in res.evals:
        lines.append(f"| {e['env_steps']} | {e['episodes']} | {e['success_rate']:.2f} | {e['completion_rate']:.2f} | "
                     f"{e['crash_rate']:.2f} | {e['out_of_road_rate']:.2f} | {e['timeout_rate']:.2f} | "
                     f"{e['mean_return']:.1f} |")
    lines += [
        "",
        f"## Final greedy evaluation ({summary['episodes']} held-out episodes, {t_eval:.0f} s)",
        "",
        f"success {summary['success_rate']:.2f}, route completion {summary['completion_rate']:.2f}, crash "
        f"{summary['crash_rate']:.2f}, out of road {summary['out_of_road_rate']:.2f}, timeout "
        f"{summary['timeout_rate']:.2f}, mean return {summary['mean_return']:.1f}, mean speed "
        f"{summary['mean_speed_kmh']:.1f} km/h.",
        "",
        "Learning curve: `curve.png` (from `train/eval.csv`); TensorBoard: `tensorboard --logdir train/tb`; "
        "the run continues with `emts train --resume train --env-steps N`.",
    ]
    if "stand-in" in (comps.get("decoder") or "") + (comps.get("experts") or ""):
        lines += ["", "Note: stand-in components were used (the shipped skill decoder or expert encoders were not "
                      "installed); the expert guidance of EMTS is then a placeholder and little is learned in a "
                      "12-minute budget."]
    return "\n".join(lines) + "\n"
