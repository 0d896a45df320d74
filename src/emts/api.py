"""Drive emts agents from your own loop: ``emts.load_agent(spec)`` (docs/api.md).

::

    agent = emts.load_agent("runs/x")            # or "pretrained:highway", "encoder:expert-aggressive"
    skill = agent.act(obs, info)                 # [T, 2] [throttle, steer]: the next decision's actions
    agent.explain()                              # what the last decision saw (keys: EXPLAIN_KEYS)

``act`` reads the observation and the env's ``info`` dict only (``speed_mps``, and ``time_left`` /
``route_completion`` for agents whose network reads the clock), so it works with any emts env,
e.g. ``gymnasium.make("emts/highway-v0")``, without access to the simulator. Execute all T
actions, then ask again (the agents were trained that way). Per-step baselines return ``[1, 2]``.

This module is a thin layer over :func:`emts.training.agent.load_trained_agent` (run dirs and
checkpoints) and :class:`emts.experts.encoder_agent.EncoderAgent` (``encoder:PATH``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import numpy as np

from emts.errors import UserError

PRETRAINED_DIR = Path(__file__).resolve().parent / "assets" / "agents"

#: The keys of :meth:`Agent.explain` (documented in docs/api.md).
EXPLAIN_KEYS = ("policy", "speed_mps", "actions", "latent", "chosen", "children", "sources", "visits", "visit_share",
                "values", "valid", "root_value", "network_value", "experts")


def _speed_of(info: Mapping) -> float:
    if "speed_mps" in info:
        return float(info["speed_mps"])
    if "speed_kmh" in info:
        return float(info["speed_kmh"]) / 3.6
    raise UserError("info has no 'speed_mps': pass the info dict that the emts env returned from reset() or step()")


class _SearchPlanner:
    """A trained run's network + search (EMTS or a baseline), acting greedily."""

    def __init__(self, trained):
        self.trained = trained
        self.adapter = trained.actor.adapter
        self.experts = getattr(self.adapter, "experts", None)
        self.decoder = getattr(self.adapter, "decoder", None)

    def reset(self, seed: int) -> None:
        self.trained.reset(None, seed)

    def skill_actions(self, latents: np.ndarray, speed: float) -> np.ndarray:
        return self.adapter.env_actions(latents, np.full(len(latents), speed))

    def decide(self, obs: np.ndarray, info: Mapping) -> dict[str, Any]:
        from emts.training.actor import progress_of

        t = self.trained
        if t.obs_shape and tuple(np.shape(obs)) != t.obs_shape:
            raise UserError(f"agent {t.name} was trained on {t.scenario} with observations {list(t.obs_shape)}; "
                            f"this env gives {list(np.shape(obs))}")
        speed = _speed_of(info)
        progress = progress_of(info)[None] if t.actor.net.config.progress_input else None
        plan = t.actor.plan(np.asarray(obs)[None], np.array([speed]), t.params, progress)
        actions = np.asarray(plan.env_actions[0], dtype=np.float64).reshape(-1, 2)
        visits = plan.visits[0].astype(np.int64)
        q = getattr(plan, "root_q", None)
        values = np.where(visits > 0, q[0], np.nan) if q is not None else np.full(len(visits), np.nan)
        experts = []
        if plan.expert_latents is not None:
            lat = plan.expert_latents[0]  # [N, d]
            acts = self.adapter.env_actions(lat, np.full(len(lat), speed))  # [N, T, 2]
            names = list(getattr(self.experts, "names", None) or [f"expert-{i}" for i in range(len(lat))])
            experts = [{"name": n, "latent": lat[i].astype(np.float32), "actions": acts[i]} for i, n in enumerate(names)]
        sources = None
        if plan.source is not None:
            from emts.search.emts_root import source_names

            sources = source_names(plan.source[0], [e["name"] for e in experts])
        return {"speed_mps": speed, "actions": actions, "latent": plan.action[0] if self.decoder is not None else None,
                "chosen": int(plan.child_index[0]), "children": plan.children[0], "sources": sources, "visits": visits,
                "visit_share": visits / max(int(visits.sum()), 1), "values": values.astype(np.float64),
                "valid": plan.valid[0].astype(bool), "root_value": float(plan.root_value[0]),
                "network_value": float(plan.network_value[0]), "experts": experts}


class _EncoderPlanner:
    """An expert intention encoder driving through the skill decoder (no search)."""

    def __init__(self, enc):
        self.enc = enc
        self.experts = enc.ensemble
        self.decoder = enc.decoder

    def reset(self, seed: int) -> None:
        pass

    def skill_actions(self, latents: np.ndarray, speed: float) -> np.ndarray:
        import torch

        with torch.no_grad():
            return self.decoder.actions(torch.from_numpy(latents), torch.full((len(latents),), speed)).numpy().astype(np.float64)

    def decide(self, obs: np.ndarray, info: Mapping) -> dict[str, Any]:
        import torch

        if tuple(np.shape(obs)) != (5, 84, 84):
            raise UserError(f"encoder agents read the [5, 84, 84] driving observation; this env gives {list(np.shape(obs))}")
        speed = _speed_of(info)
        with torch.no_grad():
            lat = self.experts.latents(np.asarray(obs)[None], torch.tensor([speed]))[0]  # [N, d]
            acts = self.decoder.actions(lat, torch.full((len(lat),), speed)).numpy().astype(np.float64)  # [N, T, 2]
        lat = lat.numpy().astype(np.float32)
        experts = [{"name": n, "latent": lat[i], "actions": acts[i]} for i, n in enumerate(self.experts.names)]
        d = lat.shape[-1]
        return {"speed_mps": speed, "actions": acts[0], "latent": lat[0], "chosen": None,
                "children": np.zeros((0, d), np.float32), "sources": [], "visits": np.zeros(0, np.int64),
                "visit_share": np.zeros(0),
                "values": np.zeros(0), "valid": np.zeros(0, bool), "root_value": None, "network_value": None,
                "experts": experts}


class Agent:
    """A loaded agent: ``act(obs, info) -> [T, 2]``, ``explain() -> dict`` (see the module docstring)."""

    def __init__(self, planner, name: str):
        self._planner = planner
        self.name = name
        self._last: dict[str, Any] | None = None

    @property
    def decoder(self):
        """The skill decoder (latent -> actions / states), or None for per-step baselines."""
        return self._planner.decoder

    def skill_actions(self, latents, speed_mps: float) -> np.ndarray | None:
        """Latent skills ``[n, d]`` decoded at ``speed_mps``: ``[n, T, 2]`` actions (None for baselines
        whose children are not latent skills)."""
        if self.decoder is None:
            return None
        lat = np.asarray(latents, dtype=np.float32).reshape(-1, self.decoder.latent_dim)
        return self._planner.skill_actions(lat, float(speed_mps))

    def reset(self, seed: int = 0) -> None:
        """Re-seed the agent's sampling (equal seeds and observations give equal decisions)."""
        self._planner.reset(int(seed))
        self._last = None

    def act(self, obs, info: Mapping) -> np.ndarray:
        """The next decision: ``[T, 2]`` float64 ``[throttle, steer]`` actions to execute in order."""
        if not isinstance(info, Mapping):
            raise UserError("act(obs, info): info must be the dict that the env returned with obs")
        out = self._planner.decide(obs, info)
        out["policy"] = self.name
        self._last = out
        return out["actions"].copy()

    def explain(self) -> dict[str, Any]:
        """The last decision: ``children [K, A]`` (root candidates: latents for EMTS), ``visits [K]``,
        ``visit_share [K]``, ``values [K]`` (search Q, NaN where unvisited), ``valid [K]``, ``chosen``
        (index into children, None without search), ``latent`` (the executed skill's z), ``actions
        [T, 2]``, ``root_value`` / ``network_value``, ``speed_mps``, and ``experts``: one dict per
        expert, ``{"name", "latent" [d], "actions" [T, 2]}`` (its proposal decoded at this speed)."""
        if self._last is None:
            raise UserError("explain() comes after act(): the agent has not decided anything yet")
        return dict(self._last)


def _pretrained_path(scenario: str) -> Path:
    from emts.envs.config import SCENARIOS

    if scenario not in SCENARIOS:
        raise UserError(f"unknown pretrained agent {scenario!r}; choose pretrained:SCENARIO with SCENARIO one of "
                        f"{', '.join(SCENARIOS)}")
    path = PRETRAINED_DIR / scenario
    if not path.exists():
        raise UserError(f"no pretrained agent for {scenario} ships with this build ({path} is missing); "
                        "train one with `emts train` and pass its run directory instead")
    return path


def load_agent(spec: str | Path, overrides: dict | None = None) -> Agent:
    """An agent from ``spec``: a run directory or checkpoint, ``pretrained:SCENARIO`` (weights shipped
    under ``emts/assets/agents/``) or ``encoder:PATH`` (an expert intention encoder, or the name of a
    shipped one: ``encoder:expert-aggressive``). ``overrides``: search / experts settings of a trained
    run, as for ``emts evaluate --agent`` (e.g. ``{"search": {"num_simulations": 10}}``)."""
    spec = str(spec)
    if spec.startswith("encoder:"):
        if overrides:
            raise UserError("overrides apply to trained runs only, not to encoder agents")
        from emts.experts.encoder_agent import EncoderAgent

        path = spec.split(":", 1)[1]
        from emts.experts.encoder import DEFAULT_EXPERTS

        if path not in DEFAULT_EXPERTS and not Path(path).is_file():
            raise UserError(f"encoder {path!r} not found: pass an encoder checkpoint (.safetensors) or one of "
                            f"{', '.join(DEFAULT_EXPERTS)}")
        return Agent(_EncoderPlanner(EncoderAgent.load(path)), spec)
    if spec.startswith("pretrained:"):
        path = _pretrained_path(spec.split(":", 1)[1])
    else:
        from emts.experts.drivers import BUILTIN_DRIVERS

        if spec in BUILTIN_DRIVERS:
            raise UserError(f"{spec} is a built-in driver that reads the simulator, not only obs and info; drive it "
                            "with `emts evaluate` or `emts render`, or load encoder:NAME for its learnt intention")
        path = Path(spec)
        if not path.exists():
            raise UserError(f"unknown agent {spec!r}: pass a run directory or checkpoint, pretrained:SCENARIO, "
                            "or encoder:PATH")
    from emts.training.agent import load_trained_agent

    return Agent(_SearchPlanner(load_trained_agent(path, overrides)), spec)
