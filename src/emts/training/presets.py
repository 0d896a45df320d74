"""Per-algorithm and per-scenario config presets (applied before the YAML file and the flags).

Precedence: ``TrainConfig`` defaults < algorithm preset < scenario preset < ``--config`` YAML
< command-line flags.

The per-step baselines decide every 0.1 s instead of every 1 s, so their discount per decision
is ``0.9 ** (1/10) ~= 0.99`` (the same horizon in seconds as EMTS's 0.9 per skill) and they use
MuZero's td_steps 5 / unroll 5 on the finer time scale.
"""

from __future__ import annotations

import copy
from typing import Any

ALGO_PRESETS: dict[str, dict[str, Any]] = {
    "emts": {},
    "muzero": {"targets": {"discount": 0.99, "td_steps": 5, "unroll_steps": 5, "policy_target": "visits"}},
    "smz-discrete": {"targets": {"discount": 0.99, "td_steps": 5, "unroll_steps": 5, "policy_target": "visits"}},
    "smz-continuous": {"targets": {"discount": 0.99, "td_steps": 5, "unroll_steps": 5, "policy_target": "visits"}},
    "efficient-imitate": {"targets": {"discount": 0.99, "td_steps": 5, "unroll_steps": 5, "policy_target": "visits"}},
}

# The toy task: a tiny network (set in build.network_config), a small search, many in-process
# envs (they cost nothing), schedules over its short budget.
TOY_PRESET: dict[str, Any] = {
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


def merge(base: dict, over: dict) -> dict:
    """Recursive dict update into a new dict (deep copies: the inputs, e.g. the presets, are never
    shared with the result, which callers go on to modify)."""
    out = copy.deepcopy(base)
    for k, v in over.items():
        out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else copy.deepcopy(v)
    return out


def preset_for(algo: str, scenario: str) -> dict:
    data = merge({}, ALGO_PRESETS.get(algo, {}))
    if scenario == "toy":
        data = merge(data, TOY_PRESET)
    return data
