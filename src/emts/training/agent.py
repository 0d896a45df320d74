"""Trained agents for ``emts evaluate --policy RUN_DIR`` (and ``emts.evaluation.agents.make_agent``).

``load_trained_agent(path)`` accepts a run directory (its latest checkpoint), a checkpoint
directory, or a checkpoint's ``model.safetensors``. The agent plans greedily (temperature 0,
no root noise) with the run's search settings and the expert schedule values of the
checkpoint, and returns a skill ``[T, 2]`` (EMTS) or one action ``[2]`` (per-step baselines).
Loading reads safetensors and JSON only (no pickle).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from emts.errors import UserError


def _checkpoint_dir(path: Path) -> Path:
    from emts.training.checkpoint import latest_checkpoint

    if path.is_file():
        if path.name != "model.safetensors":
            raise UserError(f"{path} is not a training checkpoint (expected a run directory, a checkpoint directory "
                            "or its model.safetensors)")
        return path.parent
    if (path / "state.json").is_file():
        return path
    ckpt = latest_checkpoint(path)
    if ckpt is None:
        raise UserError(f"{path} holds no training checkpoint yet")
    return ckpt


def current_speed(env) -> float:
    """Ego speed in m/s of a DrivingEnv (``env.vehicle.speed``) or of the toy env (``env.speed_mps``)."""
    s = getattr(env, "speed_mps", None)
    if s is not None:
        return float(s)
    try:
        return float(env.vehicle.speed)
    except AttributeError:
        return 0.0


def current_progress(env) -> np.ndarray:
    """``[time left, route left]`` (:func:`emts.observation.progress_of`) of an env (or a
    Gymnasium wrapper of one) with ``progress_info()``: DrivingEnv, the toy env."""
    from emts.observation import progress_of

    fn = getattr(env, "progress_info", None) or getattr(getattr(env, "unwrapped", None), "progress_info", None)
    if fn is None:
        raise UserError(f"this agent's network reads the episode's clock (network.progress_input) but "
                        f"{type(env).__name__} has no progress_info(); drive it in an emts env")
    return progress_of(fn())


class TrainedAgent:
    """A checkpointed network + search acting greedily on one env."""

    def __init__(self, actor, params, name: str, decision_steps: int, obs_shape: tuple[int, ...] = (),
                 scenario: str = ""):
        self.actor = actor
        self.obs_shape = tuple(obs_shape)
        self.scenario = scenario
        self.params = params
        self.name = name
        self.decision_steps = decision_steps
        self.last_plan = None  # the Plan of the last act() (emts trace reads where its child came from)

    def reset(self, env, seed: int) -> None:
        self.actor.rng = np.random.default_rng(seed)  # same seed -> same episode
        self.actor.gen.manual_seed(int(seed))

    def act(self, obs, env) -> np.ndarray:
        if self.obs_shape and tuple(np.shape(obs)) != self.obs_shape:
            raise UserError(f"agent {self.name} was trained on {self.scenario} with observations {list(self.obs_shape)}; "
                            f"this env gives {list(np.shape(obs))}")
        from emts.observation import batched

        progress = current_progress(env)[None] if self.actor.net.config.progress_input else None
        plan = self.actor.plan(batched(np.asarray(obs)[None], [current_speed(env)], progress), self.params)
        self.last_plan = plan
        return plan.env_actions[0]

    def chosen_source(self) -> str | None:
        """Where the last decision's child came from: ``network``, an expert's name or
        ``primitive`` (EMTS); None for the baselines or before the first decision."""
        plan = self.last_plan
        if plan is None or plan.source is None:
            return None
        from emts.search.emts_root import source_names

        names = getattr(getattr(self.actor.adapter, "experts", None), "names", None) or ()
        return source_names(plan.source[0], names)[int(plan.child_index[0])]


AGENT_OVERRIDE_SECTIONS = ("search", "experts")


def parse_agent_overrides(items) -> dict:
    """``["search.num_simulations=1", "experts.prior_correction=sampled_muzero"]`` -> nested dict.

    Only the acting settings (the ``search`` and ``experts`` sections of the run's TrainConfig)
    can change; values are YAML scalars. Raises UserError on a malformed item.
    """
    import yaml

    out: dict = {}
    for item in items or ():
        key, sep, raw = str(item).partition("=")
        parts = key.strip().split(".")
        if not sep or len(parts) < 2 or parts[0] not in AGENT_OVERRIDE_SECTIONS or not all(parts):
            raise UserError(f"--agent {item!r}: expected SECTION.KEY=VALUE with SECTION one of "
                            f"{', '.join(AGENT_OVERRIDE_SECTIONS)} (e.g. search.num_simulations=1)")
        try:
            value = yaml.safe_load(raw)
        except yaml.YAMLError:
            raise UserError(f"--agent {item!r}: the value is not a YAML scalar") from None
        node = out
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = value
    return out


def load_trained_agent(path: str | Path, overrides: dict | None = None) -> TrainedAgent:
    """The trained agent of a run or checkpoint; ``overrides`` (see ``parse_agent_overrides``)
    change its search or expert settings, e.g. to ask what the search adds over its prior."""
    from emts.config import from_dict
    from emts.networks.muzero import MuZeroNet
    from emts.training import build
    from emts.training.actor import ActParams, Actor, search_settings
    from emts.training.config import TrainConfig, without_retired_options
    from emts.utils.torchsetup import resolve_conv_bf16, setup_torch

    setup_torch(1)
    ckpt = _checkpoint_dir(Path(path))
    try:
        state = json.loads((ckpt / "state.json").read_text())
    except (OSError, ValueError):
        raise UserError(f"checkpoint state {ckpt / 'state.json'} is missing or corrupt") from None
    cfg = from_dict(TrainConfig, without_retired_options(state["config"]))
    if overrides:
        from emts.config import to_dict
        from emts.training.presets import merge

        cfg = from_dict(TrainConfig, merge(to_dict(cfg), overrides))
    parts = build.build_parts(cfg)
    net = MuZeroNet.load(ckpt / "model.safetensors", expected=parts.network_config).eval()
    net.conv_bf16 = resolve_conv_bf16(cfg.conv_bf16)
    actor = Actor(net, parts.adapter, search_settings(cfg, parts.adapter), seed=cfg.seed)
    steps = int(state["counters"]["env_steps"])
    params = ActParams(root=build.root_params(cfg, steps), temperature=0.0, noise=False,
                       simulations=cfg.search.simulations_at(steps), value_scale=cfg.search.value_scale_at(steps))
    return TrainedAgent(actor, params, f"{cfg.algo}@{steps}", parts.adapter.decision_steps, build.obs_shape(cfg),
                        cfg.scenario)
