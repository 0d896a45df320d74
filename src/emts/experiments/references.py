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
        return f"encoder:{p.parent.name}/{p.stem}" if p.parent.name else policy
    return policy


def maps_label(env) -> str:
    """The map set an env's evaluation seeds use (``env.maps``, else the protocol's default)."""
    return env.maps or ("paper" if env.protocol == "paper" else "heldout")


def reference_env(grid: Grid, scenario: str):
    """(EnvConfig, episodes) of the scenario's evaluation, from its first EMTS cell (else its first)."""
    cfg = train_config(_reference_cell(grid, scenario))
    from emts.training import build

    return build.env_config(cfg), cfg.eval.episodes  # the env the trainer evaluates in


def _row_key(row: dict) -> tuple[str, str]:
    return row["policy"], row.get("evaluation", "")


def write_references(grid: Grid, layout: Layout, scenario: str, policies: list[str], workers: int = 2,
                     finals: bool = True, redo: bool = False) -> Path:
    """Every policy on the cells' evaluation seeds and, with ``finals``, on each of the grid's final
    evaluation envs (e.g. held-out maps; rows tagged ``evaluation: NAME``).

    The file is rewritten after every (policy, evaluation) and a rerun keeps the rows it already
    holds for the same seeds (``redo`` drives them again), so an interrupted run resumes and a
    rerun with other ``policies`` adds to the table instead of replacing it."""
    import json

    from emts.config import to_dict
    from emts.evaluation.evaluate import EvalRequest, evaluate
    from emts.experiments.grid import final_env
    from emts.utils.run_info import run_info

    env, episodes = reference_env(grid, scenario)
    envs = [("", env)] + ([(name, final_env(grid, _reference_cell(grid, scenario), name))
                           for name in grid.final_evaluations] if finals else [])
    seeds = [env.eval_seed_start, env.eval_seed_start + episodes - 1]
    out = layout.results / scenario / "references.json"
    rows: list[dict] = []
    if out.is_file():
        try:
            old = json.loads(out.read_text())
        except (OSError, ValueError) as exc:
            raise UserError(f"{out}: not a references file ({exc}); move it away to start again") from None
        if old.get("episodes") == episodes and old.get("eval_seeds") == seeds:
            rows = list(old.get("references", []))  # same seeds: keep what was driven before
    done = {_row_key(r) for r in rows}

    def save(rows: list[dict]) -> None:
        atomic_write_json(out, {"grid": grid.name, "scenario": scenario, "episodes": episodes, "eval_seeds": seeds,
                                "references": rows,
                                "run_info": run_info(to_dict(env), 0, policies=[r["policy"] for r in rows])})

    for evaluation, e in envs:
        for policy in policies:
            key = (policy_label(policy), evaluation)
            if key in done and not redo:
                continue
            summary, _ = evaluate(EvalRequest(e, policy, episodes, 0, workers))
            row = {**summary, "scenario": scenario, "policy": key[0], "maps": maps_label(e),
                   **({"evaluation": evaluation} if evaluation else {})}
            rows = [r for r in rows if _row_key(r) != key] + [row]
            done.add(key)
            save(rows)
    if not out.is_file():  # nothing driven and nothing before: still an (empty) table
        save(rows)
    return out
