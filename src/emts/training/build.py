"""Factories shared by the trainer, the trained-agent loader and the benchmarks: what a config
means, read from the algorithm's and the scenario's records (``algorithms``, ``scenarios``)."""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

from emts.config import from_dict, to_dict
from emts.errors import UserError
from emts.networks.muzero import MuZeroNet, NetworkConfig
from emts.observation import stored_inputs
from emts.training.adapters import ActionAdapter, RootParams
from emts.training.algorithms import algorithm_of
from emts.training.config import TrainConfig
from emts.training.replay import ReplaySpec
from emts.training.scenarios import scenario_of


class Parts(NamedTuple):
    adapter: ActionAdapter
    decoder: Any  # skill decoder (skill-space algorithms) or None
    experts: Any  # expert ensemble (skill-space algorithms) or None
    network_config: NetworkConfig


def build_parts(cfg: TrainConfig) -> Parts:
    """Adapter (+ decoder and experts for a skill-space algorithm) and the network config it implies."""
    algo, scenario = algorithm_of(cfg), scenario_of(cfg)
    decoder = experts = None
    if algo.uses_skills:
        decoder = scenario.decoder(cfg)
        experts = scenario.experts(cfg, decoder)
        if cfg.experts.weights and len(cfg.experts.weights) != int(experts.num_experts):
            raise UserError(f"config key 'experts.weights': {len(cfg.experts.weights)} weights for "
                            f"{experts.num_experts} experts")
        if int(experts.latent_dim) != int(decoder.latent_dim):
            raise UserError(f"the experts give {experts.latent_dim}-d latents but the skill decoder takes "
                            f"{decoder.latent_dim}-d ones: train them against the same decoder")
    if algo.check is not None:
        algo.check(cfg)
    adapter = algo.make_adapter(cfg, decoder, experts)
    return Parts(adapter, decoder, experts, network_config(cfg, adapter))


def network_config(cfg: TrainConfig, adapter: ActionAdapter) -> NetworkConfig:
    base = dataclasses.replace(cfg.network, **scenario_of(cfg).network)
    return from_dict(NetworkConfig, to_dict(adapter.network_config(base)), "network.")


def obs_shape(cfg: TrainConfig) -> tuple[int, int, int]:
    return scenario_of(cfg).obs_shape(cfg)


def env_config(cfg: TrainConfig):
    return scenario_of(cfg).env_config(cfg)


def env_fn(cfg: TrainConfig) -> Callable[[], Any]:
    """A picklable factory of one training/evaluation env."""
    return scenario_of(cfg).env_fn(cfg)


def make_pool(cfg: TrainConfig, n: int):
    """n envs: in this process when the scenario's envs cost nothing (toy), else one worker process each."""
    from emts.training.selfplay import LocalEnvPool, ProcessEnvPool

    fn = env_fn(cfg)
    if scenario_of(cfg).in_process:
        return LocalEnvPool([fn] * n)
    return ProcessEnvPool(fn, n, timeout_s=cfg.selfplay.worker_timeout_s)


def eval_seeds(cfg: TrainConfig) -> list[int]:
    return scenario_of(cfg).eval_seeds(cfg)


def train_seed_limit(cfg: TrainConfig) -> int:
    return scenario_of(cfg).train_seed_limit(cfg)


def replay_spec(cfg: TrainConfig, parts: Parts, k: int) -> ReplaySpec:
    n_exp = int(parts.experts.num_experts) if parts.experts is not None else 0
    d = int(parts.experts.latent_dim) if parts.experts is not None else 0
    from emts.observation import INPUTS

    read = stored_inputs(parts.network_config)
    # reanalysis plans again from stored decisions, and planning always needs the speed (skills decode at it)
    inputs = tuple(n for n in INPUTS if n in read or (n == "speed" and cfg.targets.reanalyse_fraction > 0))
    return ReplaySpec(obs_shape(cfg), parts.adapter.action_width, k, n_exp, d, inputs,
                      improved_policy=cfg.search.root_selection == "gumbel")


def root_params(cfg: TrainConfig, env_steps: int) -> RootParams:
    return RootParams.from_config(cfg.experts, env_steps)


def new_network(cfg: TrainConfig, parts: Parts, seed: int) -> MuZeroNet:
    import torch

    from emts.utils.torchsetup import resolve_conv_bf16

    torch.manual_seed(int(seed))
    net = MuZeroNet(parts.network_config)
    net.conv_bf16 = resolve_conv_bf16(cfg.conv_bf16)
    return net
