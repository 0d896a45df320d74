"""Driving scenarios (MetaDrive), skill execution and parallel workers."""

from emts.envs.config import INTERSECTION_TASKS, SCENARIOS, EnvConfig, RewardConfig
from emts.envs.protocols import PROTOCOLS, ScenarioSpec, register_scenario, scenario_spec
from emts.envs.scenarios import OBS_SHAPE, DrivingEnv, make_env, register_envs

register_envs()

__all__ = ["EnvConfig", "RewardConfig", "SCENARIOS", "INTERSECTION_TASKS", "OBS_SHAPE", "DrivingEnv", "make_env", "register_envs",
           "PROTOCOLS", "ScenarioSpec", "register_scenario", "scenario_spec"]
