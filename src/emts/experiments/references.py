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

def _reference_cell(grid: Grid, scenario: str):
    cells = [c for c in grid.cells() if c.scenario == scenario]
    if not cells:
        raise UserError(f"grid {grid.name} has no scenario {scenario!r} (it has: {', '.join(grid.scenarios)})")
    if scenario == "toy":
        raise UserError("the toy task has no reference drivers; choose a MetaDrive scenario")
    return next((c for c in cells if c.algo == "emts"), cells[0])


def default_policies(grid: Grid, scenario: str) -> list[str]:
    """The three demonstrators, ``follower`` (does the time limit ask for overtaking?), the
    encoders that guide the scenario's EMTS cells and the shipped encoders of the scenario's
    protocol (each once)."""
    from emts.experts.drivers import EXPERTS
    from emts.experts.encoder import shipped_encoder_paths
    from emts.training.components import resolve_package_path

    env, _ = reference_env(grid, scenario)
    cfg = train_config(_reference_cell(grid, scenario))
    encoders = [resolve_package_path(p) for p in cfg.experts.encoders] if cfg.algo == "emts" else []
    encoders += list(shipped_encoder_paths(env.protocol, scenario))
    unique = list(dict.fromkeys(p.resolve() for p in encoders))
    return list(EXPERTS) + ["follower"] + [f"encoder:{p}" for p in unique]


def policy_label(policy: str) -> str:
    """``encoder:<set>/<expert>`` for an encoder file (its folder names the set: dagger, paper, ...)."""
    if policy.startswith("encoder:"):
        p = Path(policy.split(":", 1)[1])
        return f"encoder:{p.parent.name}/{p.stem}"
    return policy


def maps_label(env) -> str:
    """The map set an env's evaluation seeds use (``env.maps``, else the protocol's default)."""
    return env.maps or ("paper" if env.protocol == "paper" else "heldout")


def reference_env(grid: Grid, scenario: str):
    """(EnvConfig, episodes) of the scenario's evaluation, from its first EMTS cell (else its first)."""
    cfg = train_config(_reference_cell(grid, scenario))
    from emts.training import build

    return build.env_config(cfg), cfg.eval.episodes  # the env the trainer evaluates in


def write_references(grid: Grid, layout: Layout, scenario: str, policies: list[str], workers: int = 2,
                     finals: bool = True) -> Path:
    """Every policy on the cells' evaluation seeds and, with ``finals``, on each of the grid's final
    evaluation envs (e.g. held-out maps; rows tagged ``evaluation: NAME``)."""
    from emts.config import to_dict
    from emts.evaluation.evaluate import EvalRequest, evaluate
    from emts.experiments.grid import final_env
    from emts.utils.run_info import run_info

    env, episodes = reference_env(grid, scenario)
    envs = [("", env)] + ([(name, final_env(grid, _reference_cell(grid, scenario), name))
                           for name in grid.final_evaluations] if finals else [])
    rows = []
    for evaluation, e in envs:
        for policy in policies:
            summary, _ = evaluate(EvalRequest(e, policy, episodes, 0, workers))
            rows.append({**summary, "scenario": scenario, "policy": policy_label(policy),
                         "maps": maps_label(e),
                         **({"evaluation": evaluation} if evaluation else {})})
    out = layout.results / scenario / "references.json"
    atomic_write_json(out, {"grid": grid.name, "scenario": scenario, "episodes": episodes,
                            "eval_seeds": [env.eval_seed_start, env.eval_seed_start + episodes - 1],
                            "references": rows, "run_info": run_info(to_dict(env), 0, policies=policies)})
    return out
