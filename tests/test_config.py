import dataclasses

import pytest

from emts.config import from_dict, load_config, replace
from emts.envs.config import EnvConfig
from emts.errors import UserError


def test_defaults_and_overrides():
    cfg = load_config(EnvConfig, None, ["scenario=intersection", "reward.c1=2", "traffic_density=0.2"])
    assert cfg.scenario == "intersection" and cfg.reward.c1 == 2.0 and cfg.density == 0.2
    assert EnvConfig(scenario="intersection").density == 0.45
    assert EnvConfig().density == 0.3
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.scenario = "highway"


@pytest.mark.parametrize("override, key", [
    ("no_such_key=1", "no_such_key"),
    ("reward.c9=1", "reward.c9"),
    ("lanes=two", "lanes"),
    ("lanes=2.5", "lanes"),
    ("lanes=9", "lanes"),
    ("traffic_density=1.5", "traffic_density"),
    ("reward.c1=-1", "reward.c1"),
    ("scenario=mountain", "scenario"),
    ("intersection_tasks=[straight, flying]", "intersection_tasks"),
    ("eval_seed_start=5", "eval_seed_start"),
])
def test_invalid_values_are_rejected_naming_the_key(override, key):
    with pytest.raises(UserError) as exc:
        load_config(EnvConfig, None, [override])
    msg = str(exc.value)
    assert f"'{key}" in msg or f"'env.{key}" in msg, msg
    assert "\n" not in msg


def test_yaml_file(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("scenario: roundabout\nreward:\n  c4: 5\n")
    cfg = load_config(EnvConfig, p)
    assert cfg.scenario == "roundabout" and cfg.reward.c4 == 5.0
    p.write_text("scenario: roundabout\nreward: [1, 2\n")
    with pytest.raises(UserError, match="not valid YAML"):
        load_config(EnvConfig, p)
    with pytest.raises(UserError, match="not found"):
        load_config(EnvConfig, tmp_path / "missing.yaml")


def test_replace_revalidates():
    with pytest.raises(UserError, match="lanes"):
        replace(EnvConfig(), lanes=0)
    assert from_dict(EnvConfig, {"reward": {"c2": 0.5}}).reward.c2 == 0.5


def test_time_limit_from_route_length():
    cfg = EnvConfig(scenario="highway")
    # 250 m at 25 km/h = 36 s = 360 steps of 0.1 s
    assert cfg.max_steps(250.0) == 360
    assert replace(cfg, time_limit=77).max_steps(250.0) == 77


def test_shipped_scenario_configs_load():
    from pathlib import Path

    from emts.config import from_dict, read_yaml

    files = sorted((Path(__file__).parents[1] / "configs" / "scenarios").glob("*.yaml"))
    assert len(files) == 3
    for f in files:
        cfg = from_dict(EnvConfig, read_yaml(f)["env"], "env.")
        assert cfg.scenario == f.stem


def _train_configs():
    from pathlib import Path

    root = Path(__file__).resolve().parents[1] / "configs"
    # scenarios/ holds env configs, experiments/ experiment grids (tests/test_experiments.py)
    return sorted(p for p in root.rglob("*.yaml") if p.parent.name not in ("scenarios", "experiments"))


@pytest.mark.parametrize("path", _train_configs(), ids=lambda p: f"{p.parent.name}/{p.name}")
def test_shipped_training_configs_load(path):
    """Every training config in configs/ parses and validates as `emts train --config` reads it."""
    from types import SimpleNamespace

    from emts.training.cli import load_train_config

    cfg = load_train_config(SimpleNamespace(config_file=str(path)))
    assert cfg.env_steps >= 1 and cfg.algo in path.read_text()


@pytest.mark.parametrize("path", _train_configs(), ids=lambda p: f"{p.parent.name}/{p.name}")
def test_evaluate_reads_the_same_env_as_train_from_a_training_config(path):
    """`emts evaluate --config C` drives the env that `emts train --config C` trains in, also
    where the env settings come from the file's base (configs/demo.yaml: `base: demo`)."""
    from types import SimpleNamespace

    from emts.evaluation.cli import load_env_config
    from emts.training.cli import load_train_config

    train_env = load_train_config(SimpleNamespace(config_file=str(path))).env
    env = load_env_config(SimpleNamespace(config_file=str(path)), train_env.scenario)
    for key in ("traffic_density", "min_mean_speed_kmh", "time_limit", "protocol", "reward"):
        assert getattr(env, key) == getattr(train_env, key), (path.name, key)


def test_comparison_configs_share_the_budget_and_learning_compute():
    """configs/compare/: one env-step budget, eval schedule and learner updates per env step."""
    from types import SimpleNamespace

    from emts.training.cli import load_train_config

    cfgs = {p.stem: load_train_config(SimpleNamespace(config_file=str(p))) for p in _train_configs()
            if p.parent.name == "compare"}
    assert set(cfgs) == {"emts", "muzero", "smz-discrete", "smz-continuous", "efficient-imitate"}
    steps_per_decision = {name: (10 if name == "emts" else 1) for name in cfgs}
    updates_per_env_step = {n: c.learner.replay_ratio / c.learner.batch_size / steps_per_decision[n] for n, c in cfgs.items()}
    assert len({round(v, 9) for v in updates_per_env_step.values()}) == 1, updates_per_env_step
    for attr in ("env_steps", "seed"):
        assert len({getattr(c, attr) for c in cfgs.values()}) == 1, attr
    assert len({(c.eval.every_env_steps, c.eval.episodes) for c in cfgs.values()}) == 1
    assert len({c.learner.min_replay_decisions * steps_per_decision[n] for n, c in cfgs.items()}) == 1
    assert len({(c.search.num_simulations, c.search.num_samples) for c in cfgs.values()}) == 1


def test_the_emts_recipe_is_the_default_on_the_driving_scenarios_only():
    from types import SimpleNamespace

    from emts.training.cli import load_train_config

    none = SimpleNamespace(config_file=None)
    emts = load_train_config(none, algo="emts", scenario="roundabout")
    assert emts.network.speed_input and emts.targets.discount == 0.97 and emts.experts.primitive_children == 4
    toy = load_train_config(none, algo="emts", scenario="toy")
    assert not toy.network.speed_input and toy.targets.discount == 0.9 and toy.experts.primitive_children == 0
    muzero = load_train_config(none, algo="muzero", scenario="highway")
    assert not muzero.network.speed_input and muzero.targets.discount == 0.99 and muzero.learner.replay_ratio == 8


def test_yaml_bases_by_name_and_by_file(tmp_path):
    from types import SimpleNamespace

    from emts.config import to_dict
    from emts.training.cli import load_train_config
    from emts.training.config import TrainConfig

    def load(text: str, name: str = "c.yaml"):
        (tmp_path / name).write_text(text)
        return load_train_config(SimpleNamespace(config_file=str(tmp_path / name)))

    paper = load("base: paper\nalgo: emts\n")  # every recipe key back at its TrainConfig default
    defaults = to_dict(TrainConfig())
    assert to_dict(paper)["network"] == defaults["network"] and to_dict(paper)["targets"] == defaults["targets"]
    (tmp_path / "parent.yaml").write_text("base: demo\nenv_steps: 123\n")
    child = load("base: parent.yaml\nseed: 7\n")
    assert (child.env_steps, child.seed, child.env.traffic_density) == (123, 7, 0.1)
    for text, needle in (("base: nowhere\n", "unknown base"), ("base: missing.yaml\n", "no YAML file"),
                         ("base: c.yaml\n", "names itself")):
        with pytest.raises(UserError, match=needle):
            load(text)
