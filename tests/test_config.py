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
