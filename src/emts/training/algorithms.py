"""The algorithms, registered in one place (``ALGORITHMS``).

An algorithm is an action adapter (what a tree child is, how children are drawn, how a
decision reaches the env; :mod:`emts.training.adapters`), optionally an extension (extra loss
terms and a batch sampler, e.g. EfficientImitate's demonstrations and discriminator), and
config presets:

* ``preset``: applied on every scenario (the per-step baselines' discount and unroll);
* ``recipe``: applied on the driving scenarios on top of ``preset`` -- for EMTS the working
  recipe of the light-traffic highway runs (docs/design.md), so ``emts train`` trains with it
  and a YAML file states only what differs. The toy task keeps the paper's defaults.

Config precedence: ``TrainConfig`` defaults < ``preset`` < ``recipe`` (driving scenarios) <
the scenario's preset < ``--config`` YAML (and the bases it names) < command-line flags.

To add a baseline: write its adapter (and, if it needs them, loss terms and a batch sampler),
register it below, and add its name to ``emts.training.names.ALGOS`` (read by the command
line without importing torch).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Protocol, Sequence

import numpy as np

from emts.errors import UserError
from emts.training.adapters import (
    ActionAdapter,
    ContinuousActionAdapter,
    FullExpansionAdapter,
    LatentSkillAdapter,
    SampledDiscreteAdapter,
)
from emts.training.config import TrainConfig
from emts.training.losses import LossTerm


class Extension(Protocol):
    """What an algorithm adds to the shared learner: loss terms and (optionally) its own batches."""

    def loss_terms(self) -> Sequence[LossTerm]: ...

    def sample_batch(self, replay, batch_size: int, rng: np.random.Generator): ...


@dataclass(frozen=True)
class Algorithm:
    name: str
    # (cfg, skill decoder | None, expert ensemble | None) -> adapter
    make_adapter: Callable[[TrainConfig, Any, Any], ActionAdapter]
    uses_skills: bool = False  # acts in the skill space: needs the skill decoder and the expert ensemble
    preset: dict[str, Any] = field(default_factory=dict)
    recipe: dict[str, Any] = field(default_factory=dict)
    # (cfg, scenario record, network, adapter) -> Extension; None = the plain MuZero loss and replay batches
    extension: Callable[..., Extension] | None = None
    check: Callable[[TrainConfig], None] | None = None  # refuses a config before anything is written


# Per-step decisions every 0.1 s instead of every 1 s: discount 0.9 ** (1/10) ~= 0.99 per step
# (the same horizon in seconds as 0.9 per skill) and MuZero's td_steps 5 / unroll 5.
PER_STEP_PRESET: dict[str, Any] = {"targets": {"discount": 0.99, "td_steps": 5, "unroll_steps": 5,
                                               "policy_target": "visits"}}

SHIPPED_DAGGER_ENCODERS = [f"src/emts/assets/experts/dagger/{name}.safetensors"
                           for name in ("expert-normal", "expert-aggressive", "expert-cruise")]

# The working EMTS recipe on the driving scenarios. Why each value: docs/design.md, "The default recipe".
EMTS_RECIPE: dict[str, Any] = {
    "network": {"action_embedding": 64,  # the skill enters the dynamics as 64 features, not 3 raw inputs
                "speed_input": True,  # the representation gets the ego speed, as the decoder and the encoders do
                "progress_input": True,  # ... and the clock: [time left fraction, route left fraction]
                "log_std_min": -2.0},  # keeps f's components from collapsing to the std floor
    "experts": {"encoders": SHIPPED_DAGGER_ENCODERS,  # the DAgger-trained encoders (docs/experts.md)
                "alpha": {"start": 0.5, "end": 0.1, "decay_steps": 300000},
                "gamma": {"start": 0.5, "end": 0.0, "decay_steps": 300000},
                "normalize_prior_terms": True,  # raw densities let a sharp f take all the prior mass
                "primitive_children": 4,  # straight brake / hold / brake / accelerate children
                "primitive_stop_speed": 1.5,  # m/s: below it the braking primitives are copies of hold
                "primitive_prior_share": 0.2},  # under P_adj the primitives get ~0 prior and are never visited
    "search": {"unvisited_value": "parent"},  # an unvisited child scores its parent's value, not Q = 0
    "targets": {"discount": 0.97,  # per 1 s skill: 0.9 (authors) sees only ~10 s ahead
                "td_steps": 5},
    "temperature": {"kind": "exponential", "start": 1.0, "end": 0.25, "half_life_steps": 30000},
    "learner": {"replay_ratio": 64,  # one 64-unroll update per 1 s decision (~0.09 s on one core)
                "min_replay_decisions": 256},
    "selfplay": {"workers": 4, "groups": 2,
                 "random_child_fraction": 0.25},  # execute a uniformly drawn root child in a quarter of decisions
}


def _imitation(cfg: TrainConfig, scenario, net, adapter) -> Extension:
    from emts.training.efficient_imitate import Imitation, dataset_demos

    demos = scenario.demonstrations(cfg)
    if demos is None:
        demos = dataset_demos(tuple(cfg.imitation.data), cfg.scenario, cfg.env.protocol)
    return Imitation(cfg, net, adapter, demos)


def _check_imitation(cfg: TrainConfig) -> None:
    from emts.training.efficient_imitate import demo_roots
    from emts.training.scenarios import scenario_of

    for key in ("speed_input", "progress_input"):
        if getattr(cfg.network, key):
            raise UserError(f"config key 'network.{key}': efficient-imitate's demonstration batches carry no "
                            f"{key.split('_')[0]} yet; set it to false for this algorithm")
    if not scenario_of(cfg).has_demonstrations:
        demo_roots(tuple(cfg.imitation.data), cfg.scenario)  # missing demonstrations: fail before writing


def _efficient_imitate_adapter(cfg, decoder, experts):
    from emts.training.efficient_imitate import EfficientImitateAdapter

    return EfficientImitateAdapter(cfg.imitation.bc_children)


ALGORITHMS: dict[str, Algorithm] = {a.name: a for a in (
    Algorithm("emts", lambda cfg, decoder, experts: LatentSkillAdapter(decoder, experts), uses_skills=True,
              recipe=EMTS_RECIPE),
    Algorithm("muzero", lambda cfg, decoder, experts: FullExpansionAdapter(), preset=PER_STEP_PRESET),
    Algorithm("smz-discrete", lambda cfg, decoder, experts: SampledDiscreteAdapter(), preset=PER_STEP_PRESET),
    Algorithm("smz-continuous", lambda cfg, decoder, experts: ContinuousActionAdapter(), preset=PER_STEP_PRESET),
    Algorithm("efficient-imitate", _efficient_imitate_adapter, preset=PER_STEP_PRESET, extension=_imitation,
              check=_check_imitation),
)}


def algorithm_of(cfg_or_name: TrainConfig | str) -> Algorithm:
    name = cfg_or_name if isinstance(cfg_or_name, str) else cfg_or_name.algo
    try:
        return ALGORITHMS[name]
    except KeyError:
        raise UserError(f"unknown algo {name!r}; choose one of: {', '.join(ALGORITHMS)}") from None


def make_adapter(algo: str, decoder=None, experts=None, cfg: TrainConfig | None = None) -> ActionAdapter:
    """The adapter of a registered algorithm (``cfg`` for its options; default TrainConfig())."""
    return algorithm_of(algo).make_adapter(cfg if cfg is not None else TrainConfig(), decoder, experts)
