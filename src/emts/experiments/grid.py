"""The grid file: an experiment's single source of truth (algorithms x scenarios x seeds at one budget).

A grid file is YAML::

    name: paper                      # results/<name>/, runs/<name>/ (default: the file's stem)
    env_steps: 150000                # the budget of every cell
    scenarios: [intersection, highway, roundabout]
    seeds: [0]                       # every algorithm's seeds unless it names its own
    updates_per_env_step: 0.025      # learner updates (of learner.batch_size unrolls) per env step
    learning_starts_env_steps: 2560  # env steps collected before the first update
    held_equal:                      # TrainConfig keys, the same for every cell (written once)
      env: {protocol: paper}
      search: {num_simulations: 100, num_samples: 20}
      eval: {every_env_steps: 10000, episodes: 24}
    final_evaluations:               # a finished cell's last network is also evaluated on these envs
      heldout_maps: {maps: heldout}  # (EnvConfig keys over the cell's env; the same episodes and seeds)
    algorithms:                      # per-algorithm settings beneath the held-equal ones
      emts: {env_steps_per_decision: 10, seeds: [0, 1, 2], hours_per_cell: 2.0, settings: {experts: {...}}}
      muzero: {hours_per_cell: 3.0}

A grid can instead continue another grid's finished cells to a larger budget (the same settings,
trained on from the parent's last checkpoint; its results and runs live under its own name)::

    name: paper-300k
    continues: paper.yaml            # the parent grid file, relative to this one
    env_steps: 300000                # more than the parent's budget
    algorithms: [emts]               # optional: which of the parent's algorithms (default all) ...
    scenarios: [highway]             # ... and scenarios (default all)

Learner compute is held equal per env step, not per decision: EMTS decides once per 10-step
skill and the per-step baselines every step, so the grid derives each algorithm's
``learner.replay_ratio`` and ``learner.min_replay_decisions`` from the two env-step rates and
its ``env_steps_per_decision``; setting those keys by hand is an error. ``hours_per_cell`` (the
measured sizing, docs/experiments.md) keeps ``emts experiment run --max-hours`` from starting a
cell that cannot finish before the time limit. A cell's TrainConfig is
``emts train``'s: defaults < the algorithm/scenario preset < held_equal < the algorithm's settings.
"""

from __future__ import annotations

import fnmatch
import json
import math
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import MappingProxyType, SimpleNamespace
from typing import Any, Mapping

import yaml

from emts.errors import UserError
from emts.training.names import ALGOS, TRAIN_SCENARIOS

GRID_KEYS = ("name", "continues", "env_steps", "scenarios", "seeds", "updates_per_env_step", "learning_starts_env_steps",
             "held_equal", "algorithms", "final_evaluations")
# a grid that continues another (key continues) takes every training setting from that grid
CONTINUATION_KEYS = ("name", "continues", "env_steps", "scenarios", "algorithms")
ALGORITHM_KEYS = ("seeds", "env_steps_per_decision", "hours_per_cell", "demonstrations", "settings", "scenario_settings")
# TrainConfig keys the grid itself sets for every cell
GRID_OWNED = {"algo": "the cell", "scenario": "the cell", "seed": "the cell (seeds)", "env_steps": "env_steps",
              "learner.replay_ratio": "updates_per_env_step", "learner.min_replay_decisions": "learning_starts_env_steps"}


def _frozen(d: Mapping) -> Mapping:
    return MappingProxyType({k: _frozen(v) if isinstance(v, Mapping) else v for k, v in d.items()})


def thaw(d: Mapping) -> dict:
    """A plain (deep) dict of a frozen settings mapping."""
    return {k: thaw(v) if isinstance(v, Mapping) else v for k, v in d.items()}


def leaf_keys(d: Mapping, prefix: str = "") -> list[str]:
    out = []
    for k, v in d.items():
        if isinstance(v, Mapping) and v:
            out.extend(leaf_keys(v, f"{prefix}{k}."))
        else:
            out.append(prefix + str(k))
    return out


@dataclass(frozen=True)
class AlgorithmEntry:
    algo: str
    seeds: tuple[int, ...]
    env_steps_per_decision: int  # 10 for EMTS's 1 s skills, 1 for the per-step baselines
    settings: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))
    hours_per_cell: float | None = None  # measured sizing: a cell is not started with less time left
    demonstrations: tuple[str, int] | None = None  # (expert, episodes) the runner records before training, if none exist
    # per scenario, settings over ``settings`` (facts of that scenario, e.g. how well each expert drives there)
    scenario_settings: Mapping[str, Mapping[str, Any]] = field(default_factory=lambda: MappingProxyType({}))


@dataclass(frozen=True)
class Cell:
    """One training run of the grid: an algorithm on a scenario with a seed, at the grid's budget."""

    grid: str
    algo: str
    scenario: str
    seed: int
    env_steps: int
    settings: Mapping[str, Any]  # the TrainConfig overrides of this cell (above the presets)
    hours: float | None = None  # expected wall time of the whole cell (the grid's hours_per_cell)
    demonstrations: tuple[str, int] | None = None  # (expert, episodes) recorded before training if none exist

    @property
    def id(self) -> str:
        return f"{self.scenario}/{self.algo}/seed{self.seed}"

    def train_dict(self) -> dict:
        """What ``emts train --config`` reads for this cell (a plain dict, YAML-ready)."""
        return thaw(self.settings)


@dataclass(frozen=True)
class Grid:
    name: str
    source: Path
    env_steps: int
    scenarios: tuple[str, ...]
    updates_per_env_step: float
    learning_starts_env_steps: int
    held_equal: Mapping[str, Any]
    algorithms: tuple[AlgorithmEntry, ...]
    final_evaluations: Mapping[str, Mapping[str, Any]] = field(default_factory=lambda: MappingProxyType({}))
    parent: "Grid | None" = None  # the grid whose finished cells this one trains on further (key continues)

    def parent_cell(self, cell: Cell) -> Cell:
        """The parent grid's cell that ``cell`` continues (same algorithm, scenario and seed)."""
        if self.parent is None:
            raise ValueError(f"grid {self.name} continues no grid")
        entry = next(e for e in self.parent.algorithms if e.algo == cell.algo)
        return self.parent._cell(entry, cell.scenario, cell.seed)

    def cells(self) -> list[Cell]:
        """All cells, seed-major (every algorithm's seed 0 first, so a first figure exists early)."""
        out = []
        for entry in self.algorithms:
            for scenario in self.scenarios:
                for seed in entry.seeds:
                    out.append(self._cell(entry, scenario, seed))
        order = {e.algo: i for i, e in enumerate(self.algorithms)}
        return sorted(out, key=lambda c: (c.seed, self.scenarios.index(c.scenario), order[c.algo]))

    def _cell(self, entry: AlgorithmEntry, scenario: str, seed: int) -> Cell:
        from emts.training.presets import merge

        data = merge(merge(thaw(self.held_equal), thaw(entry.settings)), thaw(entry.scenario_settings.get(scenario, {})))
        spd = entry.env_steps_per_decision
        batch = int(data.get("learner", {}).get("batch_size", _default_batch_size()))
        data.setdefault("learner", {})
        data["learner"]["replay_ratio"] = float(self.updates_per_env_step * batch * spd)
        data["learner"]["min_replay_decisions"] = max(1, math.ceil(self.learning_starts_env_steps / spd))
        data.update(algo=entry.algo, scenario=scenario, seed=int(seed), env_steps=int(self.env_steps))
        return Cell(self.name, entry.algo, scenario, int(seed), int(self.env_steps), _frozen(data), entry.hours_per_cell,
                    entry.demonstrations)

    def select(self, pattern: str | None) -> list[Cell]:
        """Cells whose id (``scenario/algo/seedK``) matches one of the comma-separated shell patterns."""
        cells = self.cells()
        if not pattern:
            return cells
        pats = [p.strip() for p in pattern.split(",") if p.strip()]
        for p in pats:
            if not any(fnmatch.fnmatchcase(c.id, p) for c in cells):
                raise UserError(f"--cells {p!r} matches no cell of grid {self.name} (cell ids look like "
                                f"{cells[0].id}; e.g. 'highway/*' or '*/emts/*')")
        return [c for c in cells if any(fnmatch.fnmatchcase(c.id, p) for p in pats)]


def _demonstrations(where: str, value: Any) -> tuple[str, int] | None:
    """``{expert: NAME, episodes: N}`` -> (NAME, N); None if absent."""
    if value is None:
        return None
    from emts.experts.drivers import BUILTIN_DRIVERS

    if not isinstance(value, dict) or set(value) != {"expert", "episodes"}:
        raise UserError(f"{where}: key 'demonstrations' must be {{expert: NAME, episodes: N}}, got {value!r}")
    if value["expert"] not in BUILTIN_DRIVERS:
        raise UserError(f"{where}: key 'demonstrations': unknown expert {value['expert']!r} (choose from: "
                        f"{', '.join(BUILTIN_DRIVERS)})")
    episodes = _number(f"{where}: key 'demonstrations.episodes'", value["episodes"], integer=True, low=1)
    return str(value["expert"]), int(episodes)


def _default_batch_size() -> int:
    from emts.training.config import LearnerConfig

    return LearnerConfig().batch_size


def _check_keys(where: str, data: Mapping, allowed: tuple[str, ...]) -> None:
    unknown = [k for k in data if k not in allowed]
    if unknown:
        raise UserError(f"{where}: unknown key {unknown[0]!r} (valid keys: {', '.join(allowed)})")


def _int_list(where: str, value: Any) -> tuple[int, ...]:
    if not isinstance(value, list) or not value or any(isinstance(v, bool) or not isinstance(v, int) or v < 0
                                                       for v in value):
        raise UserError(f"{where}: expected a non-empty list of seeds (integers >= 0), got {value!r}")
    if len(set(value)) != len(value):
        raise UserError(f"{where}: seed listed twice in {value!r}")
    return tuple(value)


def _number(where: str, value: Any, *, integer: bool, low: float) -> Any:
    ok = isinstance(value, int) if integer else isinstance(value, (int, float))
    if isinstance(value, bool) or not ok or value < low:
        kind = "an integer" if integer else "a number"
        raise UserError(f"{where}: expected {kind} >= {low:g}, got {value!r}")
    return value


def load_grid(path: str | Path, *, check_configs: bool = True) -> Grid:
    """Read and check a grid file; ``check_configs`` also builds every cell's TrainConfig (the way
    ``emts train --config`` does), so an unknown or out-of-range training key fails here, naming it."""
    from emts.config import read_yaml

    path = Path(path)
    data = read_yaml(path)
    src = f"grid file {path}"
    if "continues" in data:
        return _load_continuation(path, data, src, check_configs)
    _check_keys(src, data, GRID_KEYS)
    for key in ("env_steps", "scenarios", "algorithms"):
        if key not in data:
            raise UserError(f"{src}: missing key {key!r}")
    name = _grid_name(src, data.get("name", path.stem))
    env_steps = _number(f"{src}: key 'env_steps'", data["env_steps"], integer=True, low=1)
    scenarios = data["scenarios"]
    if not isinstance(scenarios, list) or not scenarios:
        raise UserError(f"{src}: key 'scenarios' must be a non-empty list")
    for s in scenarios:
        if s not in TRAIN_SCENARIOS:
            raise UserError(f"{src}: unknown scenario {s!r} (choose from: {', '.join(TRAIN_SCENARIOS)})")
    if len(set(scenarios)) != len(scenarios):
        raise UserError(f"{src}: a scenario is listed twice in {scenarios!r}")
    seeds = _int_list(f"{src}: key 'seeds'", data.get("seeds", [0]))
    upd = float(_number(f"{src}: key 'updates_per_env_step'", data.get("updates_per_env_step", 0.025),
                        integer=False, low=0))
    starts = _number(f"{src}: key 'learning_starts_env_steps'", data.get("learning_starts_env_steps", 2560),
                     integer=True, low=0)
    held = data.get("held_equal") or {}
    if not isinstance(held, dict):
        raise UserError(f"{src}: key 'held_equal' must be a mapping of TrainConfig sections")
    held_keys = set(leaf_keys(held))
    _check_owned(f"{src}: held_equal", held_keys)
    algos = data["algorithms"]
    if not isinstance(algos, dict) or not algos:
        raise UserError(f"{src}: key 'algorithms' must be a mapping algorithm -> its settings")
    entries = []
    for algo, spec in algos.items():
        if algo not in ALGOS:
            raise UserError(f"{src}: unknown algorithm {algo!r} (choose from: {', '.join(ALGOS)})")
        where = f"{src}: algorithm {algo}"
        spec = spec or {}
        if not isinstance(spec, dict):
            raise UserError(f"{where}: expected a mapping with keys {', '.join(ALGORITHM_KEYS)}")
        _check_keys(where, spec, ALGORITHM_KEYS)
        settings = _settings(f"{where} settings", spec.get("settings"), held_keys)
        per_scenario = spec.get("scenario_settings") or {}
        if not isinstance(per_scenario, dict):
            raise UserError(f"{where}: key 'scenario_settings' must map scenarios to TrainConfig sections")
        for scen, over in per_scenario.items():
            if scen not in scenarios:
                raise UserError(f"{where}: scenario_settings names {scen!r}, which is not one of the grid's scenarios "
                                f"({', '.join(scenarios)})")
            _settings(f"{where} scenario_settings.{scen}", over, held_keys)
        spd = _number(f"{where}: key 'env_steps_per_decision'", spec.get("env_steps_per_decision", 1), integer=True,
                      low=1)
        hours = spec.get("hours_per_cell")
        if hours is not None:
            hours = float(_number(f"{where}: key 'hours_per_cell'", hours, integer=False, low=0))
        entries.append(AlgorithmEntry(algo, _int_list(f"{where}: key 'seeds'", spec["seeds"]) if "seeds" in spec
                                      else seeds, spd, _frozen(settings), hours,
                                      _demonstrations(where, spec.get("demonstrations")), _frozen(per_scenario)))
    finals = data.get("final_evaluations") or {}
    if not isinstance(finals, dict) or any(not isinstance(k, str) or not k.replace("_", "").replace("-", "").isalnum()
                                           or not isinstance(v, dict) for k, v in finals.items()):
        raise UserError(f"{src}: key 'final_evaluations' must map plain names to env settings, e.g. "
                        "{heldout_maps: {maps: heldout}}")
    grid = Grid(name, path, env_steps, tuple(scenarios), upd, starts, _frozen(held), tuple(entries), _frozen(finals))
    if check_configs:
        _check_cell_configs(grid)
    return grid


def _grid_name(src: str, name: Any) -> str:
    if not isinstance(name, str) or not name or "/" in name or name.startswith("."):
        raise UserError(f"{src}: key 'name' must be a plain folder name, got {name!r}")
    return name


def _check_cell_configs(grid: Grid) -> None:
    for cell in grid.cells():
        cfg = train_config(cell)
        for fname in grid.final_evaluations:
            final_env(grid, cell, fname, cfg)


def _load_continuation(path: Path, data: Mapping, src: str, check_configs: bool) -> Grid:
    """A grid with ``continues: PARENT.yaml``: the parent's cells (those of the algorithms and
    scenarios named) with the same settings at a larger budget. ``hours_per_cell`` scales with the
    env steps still to train."""
    _check_keys(f"{src} (it continues a grid, which sets everything else)", data, CONTINUATION_KEYS)
    ref = data["continues"]
    if not isinstance(ref, str) or not ref:
        raise UserError(f"{src}: key 'continues' must name the grid file it continues, e.g. paper.yaml")
    parent_path = path.parent / ref
    if not parent_path.is_file():
        raise UserError(f"{src}: key 'continues': no grid file {parent_path}")
    if parent_path.resolve() == path.resolve():
        raise UserError(f"{src}: key 'continues' names the file itself")
    parent = load_grid(parent_path, check_configs=False)
    if parent.parent is not None:
        raise UserError(f"{src}: key 'continues': {parent_path} continues a grid itself; continue that one instead")
    name = _grid_name(src, data.get("name", path.stem))
    if name == parent.name:
        raise UserError(f"{src}: key 'name' must differ from the grid it continues ({parent.name}): "
                        "its results and runs live under its own name")
    if "env_steps" not in data:
        raise UserError(f"{src}: missing key 'env_steps'")
    env_steps = _number(f"{src}: key 'env_steps'", data["env_steps"], integer=True, low=parent.env_steps + 1)
    scenarios = data.get("scenarios", list(parent.scenarios))
    algos = data.get("algorithms", [e.algo for e in parent.algorithms])
    for key, value, known in (("scenarios", scenarios, parent.scenarios),
                              ("algorithms", algos, [e.algo for e in parent.algorithms])):
        if not isinstance(value, list) or not value or len(set(value)) != len(value):
            raise UserError(f"{src}: key {key!r} must be a list of distinct names")
        for v in value:
            if v not in known:
                raise UserError(f"{src}: key {key!r}: {v!r} is not one of the {key} of grid {parent.name} "
                                f"({', '.join(known)})")
    scale = (env_steps - parent.env_steps) / parent.env_steps
    entries = tuple(replace(e, hours_per_cell=None if e.hours_per_cell is None else e.hours_per_cell * scale)
                    for e in parent.algorithms if e.algo in algos)
    grid = Grid(name, path, env_steps, tuple(s for s in parent.scenarios if s in scenarios),
                parent.updates_per_env_step, parent.learning_starts_env_steps, parent.held_equal, entries,
                parent.final_evaluations, parent)
    if check_configs:
        _check_cell_configs(grid)
    return grid


def final_env(grid: Grid, cell: Cell, name: str, cfg=None):
    """The EnvConfig of the cell's final evaluation ``name``: the env it is evaluated in during
    training, with the evaluation's env settings over it."""
    from emts.config import from_dict, to_dict
    from emts.envs.config import EnvConfig
    from emts.training import build
    from emts.training.presets import merge

    cfg = cfg if cfg is not None else train_config(cell)
    if cell.scenario == "toy":
        raise UserError(f"grid {grid.name}: final_evaluations need a MetaDrive scenario, and {cell.id} is the toy task")
    try:
        return from_dict(EnvConfig, merge(to_dict(build.env_config(cfg)), thaw(grid.final_evaluations[name])), "env.")
    except UserError as exc:
        raise UserError(f"grid {grid.name}, final evaluation {name}: {exc}") from None


def _settings(where: str, value: Any, held_keys: set[str]) -> dict:
    """An algorithm's TrainConfig overrides (``settings`` or one scenario's ``scenario_settings``):
    a mapping of sections, no grid-owned key, no held-equal key set again."""
    value = value or {}
    if not isinstance(value, dict):
        raise UserError(f"{where}: expected a mapping of TrainConfig sections")
    keys = set(leaf_keys(value))
    _check_owned(where, keys)
    clash = sorted(keys & held_keys)
    if clash:
        raise UserError(f"{where} sets {clash[0]!r}, which is held equal (held_equal); set it in one place")
    return value


def _check_owned(where: str, keys: set[str]) -> None:
    for key in sorted(keys):
        if key in GRID_OWNED:
            raise UserError(f"{where}: key {key!r} is set by the grid ({GRID_OWNED[key]}); remove it")


def train_config(cell: Cell):
    """The cell's TrainConfig, built by ``emts train``'s own loader from the YAML the runner hands it."""
    from emts.training.cli import load_train_config

    with tempfile.TemporaryDirectory() as tmp:
        f = Path(tmp) / "cell.yaml"
        f.write_text(cell_yaml(cell))
        try:
            return load_train_config(SimpleNamespace(config_file=str(f)))
        except UserError as exc:
            raise UserError(f"grid {cell.grid}, cell {cell.id}: {exc}") from None


def cell_yaml(cell: Cell) -> str:
    head = f"# cell {cell.id} of grid {cell.grid} (written by `emts experiment run`; edit the grid file instead)\n"
    return head + yaml.safe_dump(cell.train_dict(), sort_keys=True)


def config_json(cfg) -> dict:
    """A TrainConfig as the JSON the trainer writes (tuples as lists)."""
    from emts.config import to_dict

    return json.loads(json.dumps(to_dict(cfg)))
