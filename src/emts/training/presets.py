"""Config presets: the algorithm's and the scenario's records, merged (applied before the YAML
file and the flags), and named bases a YAML file can start from.

Precedence: ``TrainConfig`` defaults < algorithm preset < algorithm recipe (driving scenarios)
< scenario preset < ``--config`` YAML (after the base it names) < command-line flags.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any


def merge(base: dict, over: dict) -> dict:
    """Recursive dict update into a new dict (deep copies: the inputs, e.g. the presets, are never
    shared with the result, which callers go on to modify)."""
    out = copy.deepcopy(base)
    for k, v in over.items():
        out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else copy.deepcopy(v)
    return out


def preset_for(algo: str, scenario: str) -> dict:
    from emts.training.algorithms import algorithm_of
    from emts.training.scenarios import scenario_of

    a, s = algorithm_of(algo), scenario_of(scenario)
    data = merge({}, a.preset)
    if s.uses_algorithm_recipe:
        data = merge(data, a.recipe)
    return merge(data, s.preset)


# ``make run`` (emts.training.demo): EMTS with its recipe on the highway in light traffic (density
# 0.1; the scenario default is 0.3) at a 20 km/h passing limit, with crash, leaving the road and
# the timeout all costing as much as five skills of progress; about 7 minutes on 2 cores.
# configs/demo.yaml names it (``base: demo``), so the demo has this one copy.
DEMO_CONFIG: dict[str, Any] = {
    "algo": "emts", "scenario": "highway", "env_steps": 24000, "seed": 0,
    "env": {"traffic_density": 0.1, "min_mean_speed_kmh": 20.0,
            "reward": {"crash": -5.0, "out_of_road": -5.0, "timeout": -5.0}},
    "eval": {"every_env_steps": 8000, "episodes": 8, "workers": 2},
    "checkpoint": {"every_env_steps": 8000},
    "log": {"every_decisions": 100},
}


def with_presets(data: dict, algo: str | None = None, scenario: str | None = None) -> dict:
    """``data`` (a config file's keys) over the presets of its algorithm and scenario (``algo`` /
    ``scenario`` override the file's; defaults emts on the highway)."""
    algo = algo or data.get("algo", "emts")
    scenario = scenario or data.get("scenario", "highway")
    out = merge(preset_for(algo, scenario), data)
    out["algo"], out["scenario"] = algo, scenario
    return out


def paper_base() -> dict[str, Any]:
    """EMTS as the paper and the authors' code set it: every key of the EMTS recipe back at its
    ``TrainConfig`` default (no speed or clock input, no primitives, discount 0.9, td_steps 2, ...)."""
    from emts.config import to_dict
    from emts.training.algorithms import EMTS_RECIPE
    from emts.training.config import TrainConfig

    defaults = to_dict(TrainConfig())

    def at(recipe: dict, default: dict) -> dict:
        return {k: at(v, default[k]) if isinstance(v, dict) else copy.deepcopy(default[k]) for k, v in recipe.items()}

    return at(EMTS_RECIPE, defaults)


def named_bases() -> dict[str, dict[str, Any]]:
    """Bases a YAML file names with ``base: NAME`` (instead of a path to another YAML file)."""
    return {"demo": DEMO_CONFIG, "paper": paper_base()}


def read_config_file(path: str | Path, _seen: tuple[Path, ...] = ()) -> dict:
    """A training YAML file with its ``base`` resolved: ``base: NAME`` (a named base, see
    :func:`named_bases`) or ``base: FILE.yaml`` (relative to this file); the file's own keys
    override the base's."""
    from emts.config import read_yaml
    from emts.errors import UserError

    p = Path(path)
    data = read_yaml(p)
    base = data.pop("base", None)
    if base is None:
        return data
    if not isinstance(base, str) or not base:
        raise UserError(f"{p}: config key 'base' must name a base ({', '.join(named_bases())}) or a YAML file")
    if base.endswith((".yaml", ".yml")):
        bp = (p.parent / base).resolve()
        if bp in _seen or bp == p.resolve():
            raise UserError(f"{p}: config key 'base': {base} names itself through its bases")
        if not bp.is_file():
            raise UserError(f"{p}: config key 'base': no YAML file at {bp}")
        return merge(read_config_file(bp, (*_seen, p.resolve())), data)
    bases = named_bases()
    if base not in bases:
        raise UserError(f"{p}: config key 'base': unknown base {base!r}; choose one of {', '.join(bases)} or a YAML file")
    return merge(bases[base], data)
