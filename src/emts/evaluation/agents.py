"""Policy specs -> agents.

An agent acts on a :class:`~emts.envs.DrivingEnv`: ``act`` returns one action ``[2]`` (a
per-step driver) or a skill ``[T, 2]`` (executed without re-planning). Specs:

* a built-in driver name: ``idm``, ``ppo-expert``, ``random``, ``constant``;
* ``encoder:PATH``: an expert intention encoder driving through the skill decoder;
* a trained run directory or checkpoint file (EMTS and the baselines);
* ``pretrained:SCENARIO``: the network shipped for that scenario (``emts/assets/agents/``).
"""

from __future__ import annotations

from pathlib import Path

from emts.errors import UserError
from emts.experts.drivers import BUILTIN_DRIVERS, make_driver


def make_agent(spec: str, agent_overrides: tuple[str, ...] = ()):
    """A policy from its spec; ``agent_overrides`` (``SECTION.KEY=VALUE``) apply to trained runs only."""
    if agent_overrides and (spec in BUILTIN_DRIVERS or spec.startswith("encoder:")):
        raise UserError("--agent overrides apply to trained runs only, not to built-in drivers or encoders")
    if spec in BUILTIN_DRIVERS:
        return make_driver(spec)
    if spec.startswith("encoder:"):
        try:
            from emts.experts.encoder_agent import EncoderAgent
        except ImportError:
            raise UserError("expert intention encoders are not available in this build") from None
        return EncoderAgent.load(spec.split(":", 1)[1])
    if spec.startswith("pretrained:"):
        from emts.api import _pretrained_path

        path = _pretrained_path(spec.split(":", 1)[1])
    else:
        path = Path(spec)
    if path.exists():
        try:
            from emts.training.agent import load_trained_agent
        except ImportError:
            raise UserError(f"{spec} looks like a checkpoint, but trained agents are not available in this build") from None
        from emts.training.agent import parse_agent_overrides

        return load_trained_agent(path, parse_agent_overrides(agent_overrides))
    raise UserError(f"unknown policy {spec!r}: use a built-in driver ({', '.join(BUILTIN_DRIVERS)}), "
                    "encoder:PATH, pretrained:SCENARIO, or an existing run directory / checkpoint")
