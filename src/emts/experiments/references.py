"""``emts experiment references``: the drivers alone on each scenario's evaluation seeds.

The experts and their intention encoders drive (no search, no learning) with the grid's own
env settings on the seeds every cell's evaluation uses (the trainer evaluates on
``env.eval_seed_start + i``, ``i < eval.episodes``; ``emts evaluate`` with seed offset 0 drives
the same ones). The summaries go to ``results/<grid>/<scenario>/references.json``, which
``emts figures`` puts beside the algorithms' table.
"""

from __future__ import annotations

from pathlib import Path

from emts.errors import UserError
from emts.experiments.grid import Grid, train_config
from emts.experiments.state import Layout
from emts.utils.io import atomic_write_json

ASSETS = Path(__file__).resolve().parents[1] / "assets" / "experts"


def default_policies() -> list[str]:
    """The built-in expert drivers and the shipped encoders of the default protocol."""
    from emts.experts.drivers import EXPERTS

    return list(EXPERTS) + [f"encoder:{p}" for p in sorted(ASSETS.glob("*.safetensors"))]


def reference_env(grid: Grid, scenario: str):
    """(EnvConfig, episodes) of the scenario's evaluation, from its first EMTS cell (else its first)."""
    cells = [c for c in grid.cells() if c.scenario == scenario]
    if not cells:
        raise UserError(f"grid {grid.name} has no scenario {scenario!r} (it has: {', '.join(grid.scenarios)})")
    if scenario == "toy":
        raise UserError("the toy task has no reference drivers; choose a MetaDrive scenario")
    cell = next((c for c in cells if c.algo == "emts"), cells[0])
    cfg = train_config(cell)
    from emts.training import build

    return build.env_config(cfg), cfg.eval.episodes  # the env the trainer evaluates in


def write_references(grid: Grid, layout: Layout, scenario: str, policies: list[str], workers: int = 2) -> Path:
    from emts.config import to_dict
    from emts.evaluation.evaluate import EvalRequest, evaluate
    from emts.utils.run_info import run_info

    env, episodes = reference_env(grid, scenario)
    rows = []
    for policy in policies:
        summary, _ = evaluate(EvalRequest(env, policy, episodes, 0, workers))
        name = f"encoder:{Path(policy.split(':', 1)[1]).stem}" if policy.startswith("encoder:") else policy
        rows.append({**summary, "scenario": scenario, "policy": name})
    out = layout.results / scenario / "references.json"
    atomic_write_json(out, {"grid": grid.name, "scenario": scenario, "episodes": episodes,
                            "eval_seeds": [env.eval_seed_start, env.eval_seed_start + episodes - 1],
                            "references": rows, "run_info": run_info(to_dict(env), 0, policies=policies)})
    return out
