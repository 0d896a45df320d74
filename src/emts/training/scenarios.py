"""What training needs to know about a scenario, one record each (the registry ``TRAINING_SCENARIOS``).

A record says how to build the scenario's envs and where they run, which seeds train and
which evaluate, its observation shape, the config preset it brings, and -- for the toy task --
the built-in skill decoder, experts and demonstrations that stand in for the shipped ones.
The driving scenarios (MetaDrive: highway, roundabout, intersection) share one record type;
the toy lane task (:mod:`emts.training.toy`) is a record of its own, so no code asks
"is this the toy task?".

To add a scenario: a MetaDrive map registered in ``emts.envs`` (``SCENARIOS``) gets its record
here automatically; a task of its own gets a ``TrainingScenario`` subclass registered below
(and its name in ``emts.training.names.TRAIN_SCENARIOS``, which the command line reads without
importing torch).
"""

from __future__ import annotations

import dataclasses
from functools import partial
from typing import Any, Callable

from emts.envs.config import SCENARIOS
from emts.errors import UserError
from emts.training.config import TrainConfig
from emts.training.toy import TOY_NETWORK


class TrainingScenario:
    """Base record; see the module docstring. Subclasses fill in the methods."""

    name: str = ""
    in_process: bool = False  # envs cost nothing to step: keep them in the trainer's process
    uses_algorithm_recipe: bool = True  # the algorithms' driving recipe (algorithms.Algorithm.recipe) applies
    preset: dict[str, Any] = {}  # config values this scenario brings (after the algorithm's preset)
    network: dict[str, Any] = {}  # NetworkConfig fields the scenario fixes (observation size, network size)
    has_demonstrations: bool = False  # demonstrations() gives built-in ones (else they are read from imitation.data)

    def obs_shape(self, cfg: TrainConfig) -> tuple[int, int, int]:
        raise NotImplementedError

    def env_config(self, cfg: TrainConfig):
        return cfg.env

    def env_fn(self, cfg: TrainConfig) -> Callable[[], Any]:
        """A picklable factory of one training/evaluation env."""
        raise NotImplementedError

    def eval_seeds(self, cfg: TrainConfig) -> list[int]:
        raise NotImplementedError

    def train_seed_limit(self, cfg: TrainConfig) -> int:
        raise NotImplementedError

    def decoder(self, cfg: TrainConfig):
        from emts.training.components import load_decoder

        return load_decoder(cfg.skills.decoder)

    def experts(self, cfg: TrainConfig, decoder):
        from emts.training.components import load_experts

        if cfg.experts.source == "toy":
            raise UserError("config key 'experts.source': the toy experts read the toy task's observation; "
                            "use auto, default or stand-in on MetaDrive")
        return load_experts(cfg.experts.source, decoder, cfg.experts.encoders)

    def demonstrations(self, cfg: TrainConfig):
        """Built-in expert demonstrations (EfficientImitate), or None: read ``imitation.data``."""
        return None


class DrivingScenario(TrainingScenario):
    """A MetaDrive scenario of the paper: one engine per worker process."""

    def __init__(self, name: str):
        self.name = name

    def obs_shape(self, cfg):
        from emts.envs.scenarios import OBS_SHAPE

        return OBS_SHAPE

    def env_config(self, cfg):
        return dataclasses.replace(cfg.env, scenario=self.name)

    def env_fn(self, cfg):
        from emts.envs.scenarios import make_env

        return partial(make_env, self.name, self.env_config(cfg))

    def eval_seeds(self, cfg):
        return [cfg.env.eval_seed_start + i for i in range(cfg.eval.episodes)]

    def train_seed_limit(self, cfg):
        return cfg.env.train_seeds


TOY_SEED_LIMIT = 1_000_000  # training seeds [0, limit); evaluation seeds start at the limit


class ToyScenario(TrainingScenario):
    """The toy lane task (:mod:`emts.training.toy`): a tiny network, a small search, many
    in-process envs (they cost nothing), schedules over its short budget, and its own
    decoder (the stand-in ramp decoder is its car's dynamics), experts and demonstrations."""

    name = "toy"
    in_process = True
    uses_algorithm_recipe = False  # the driving recipe is tuned for MetaDrive; the toy keeps the paper's defaults
    has_demonstrations = True
    preset = {
        "env_steps": 20000,
        "search": {"num_simulations": 16, "num_samples": 8},
        "experts": {"alpha": {"start": 0.5, "end": 0.1, "decay_steps": 20000},
                    "gamma": {"start": 0.5, "end": 0.0, "decay_steps": 20000}},
        "temperature": {"kind": "exponential", "start": 1.0, "end": 0.25, "half_life_steps": 5000},
        "learner": {"lr": 1e-3, "replay_ratio": 32, "min_replay_decisions": 64},
        "replay": {"capacity_decisions": 20000},
        "selfplay": {"workers": 16, "groups": 1},
        "eval": {"every_env_steps": 2500, "episodes": 32, "workers": 32},
        "checkpoint": {"every_env_steps": 2500},
        "log": {"tensorboard": False, "every_decisions": 200},
    }
    network = TOY_NETWORK

    def obs_shape(self, cfg):
        from emts.training.toy import OBS_SHAPE

        return OBS_SHAPE

    def env_fn(self, cfg):
        from emts.training.toy import make_toy_env

        return partial(make_toy_env, cfg.toy)

    def eval_seeds(self, cfg):
        return [TOY_SEED_LIMIT + i for i in range(cfg.eval.episodes)]

    def train_seed_limit(self, cfg):
        return TOY_SEED_LIMIT

    def decoder(self, cfg):
        from emts.training.components import RampControlDecoder

        return RampControlDecoder()  # the toy's dynamics are this decoder's bicycle

    def experts(self, cfg, decoder):
        from emts.training.toy import ToyExperts

        return ToyExperts(cfg.toy)

    def demonstrations(self, cfg):
        from emts.training.efficient_imitate import toy_demos

        return toy_demos(cfg.toy, cfg.imitation.toy_episodes)


TRAINING_SCENARIOS: dict[str, TrainingScenario] = {
    **{name: DrivingScenario(name) for name in SCENARIOS},  # every MetaDrive scenario of emts.envs
    "toy": ToyScenario(),
}


def scenario_of(cfg_or_name: TrainConfig | str) -> TrainingScenario:
    name = cfg_or_name if isinstance(cfg_or_name, str) else cfg_or_name.scenario
    try:
        return TRAINING_SCENARIOS[name]
    except KeyError:
        raise UserError(f"unknown scenario {name!r}; choose one of: {', '.join(TRAINING_SCENARIOS)}") from None
