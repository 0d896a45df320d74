"""Factories shared by the trainer, the trained-agent loader and the benchmarks."""

from __future__ import annotations

import dataclasses
from functools import partial
from typing import Any, Callable, NamedTuple

from emts.config import from_dict, to_dict
from emts.errors import UserError
from emts.networks.muzero import MuZeroNet, NetworkConfig
from emts.training.adapters import ActionAdapter, RootParams, make_adapter
from emts.training.config import TrainConfig
from emts.training.replay import ReplaySpec


class Parts(NamedTuple):
    adapter: ActionAdapter
    decoder: Any  # skill decoder (EMTS) or None
    experts: Any  # expert ensemble (EMTS) or None
    network_config: NetworkConfig


def build_parts(cfg: TrainConfig) -> Parts:
    """Adapter (+ decoder and experts for EMTS) and the network config it implies."""
    decoder = experts = None
    if cfg.algo == "emts":
        from emts.training.components import load_decoder, load_experts

        if cfg.is_toy:
            from emts.training.components import RampControlDecoder

            decoder = RampControlDecoder()  # the toy's dynamics are this decoder's bicycle
        else:
            decoder = load_decoder(cfg.skills.decoder)
        if cfg.experts.source == "toy" and not cfg.is_toy:
            raise UserError("config key 'experts.source': the toy experts read the toy task's observation; "
                            "use auto, default or stand-in on MetaDrive")
        experts = load_experts("toy" if cfg.is_toy else cfg.experts.source, cfg.toy, decoder, cfg.experts.encoders)
        if cfg.experts.weights and len(cfg.experts.weights) != int(experts.num_experts):
            raise UserError(f"config key 'experts.weights': {len(cfg.experts.weights)} weights for "
                            f"{experts.num_experts} experts")
        if int(experts.latent_dim) != int(decoder.latent_dim):
            raise UserError(f"the experts give {experts.latent_dim}-d latents but the skill decoder takes "
                            f"{decoder.latent_dim}-d ones: train them against the same decoder")
    for key in ("speed_input", "progress_input"):
        if cfg.algo == "efficient-imitate" and getattr(cfg.network, key):
            raise UserError(f"config key 'network.{key}': efficient-imitate's demonstration batches carry no "
                            f"{key.split('_')[0]} yet; set it to false for this algorithm")
    adapter = make_adapter(cfg.algo, decoder, experts, cfg.imitation.bc_children)
    return Parts(adapter, decoder, experts, network_config(cfg, adapter))


def network_config(cfg: TrainConfig, adapter: ActionAdapter) -> NetworkConfig:
    base = cfg.network
    if cfg.is_toy:
        from emts.training.toy import TOY_NETWORK

        base = dataclasses.replace(base, **TOY_NETWORK)
    return from_dict(NetworkConfig, to_dict(adapter.network_config(base)), "network.")


def obs_shape(cfg: TrainConfig) -> tuple[int, int, int]:
    if cfg.is_toy:
        from emts.training.toy import OBS_SHAPE

        return OBS_SHAPE
    from emts.envs.scenarios import OBS_SHAPE

    return OBS_SHAPE


def env_config(cfg: TrainConfig):
    return dataclasses.replace(cfg.env, scenario=cfg.scenario) if not cfg.is_toy else cfg.env


def env_fn(cfg: TrainConfig) -> Callable[[], Any]:
    """A picklable factory of one training/evaluation env."""
    if cfg.is_toy:
        from emts.training.toy import make_toy_env

        return partial(make_toy_env, cfg.toy)
    from emts.envs.scenarios import make_env

    return partial(make_env, cfg.scenario, env_config(cfg))


def make_pool(cfg: TrainConfig, n: int):
    """n envs: in this process for the toy task, else one MetaDrive worker process each."""
    from emts.training.selfplay import LocalEnvPool, ProcessEnvPool

    fn = env_fn(cfg)
    if cfg.is_toy:
        return LocalEnvPool([fn] * n)
    return ProcessEnvPool(fn, n, timeout_s=cfg.selfplay.worker_timeout_s)


def eval_seeds(cfg: TrainConfig) -> list[int]:
    start = 1_000_000 if cfg.is_toy else cfg.env.eval_seed_start
    return [start + i for i in range(cfg.eval.episodes)]


def train_seed_limit(cfg: TrainConfig) -> int:
    return 1_000_000 if cfg.is_toy else cfg.env.train_seeds


def replay_spec(cfg: TrainConfig, parts: Parts, k: int) -> ReplaySpec:
    n_exp = int(parts.experts.num_experts) if parts.experts is not None else 0
    d = int(parts.experts.latent_dim) if parts.experts is not None else 0
    net = parts.network_config
    return ReplaySpec(obs_shape(cfg), parts.adapter.action_width, k, n_exp, d, bool(net.speed_input),
                      bool(net.progress_input))


def root_params(cfg: TrainConfig, env_steps: int) -> RootParams:
    e = cfg.experts
    return RootParams(alpha=e.alpha.value(env_steps), gamma=e.gamma.value(env_steps), prior_correction=e.prior_correction,
                      normalize_terms=e.normalize_prior_terms, expert_weights=tuple(e.weights),
                      density_space=e.density_space, expert_children=e.expert_children,
                      primitive_children=e.primitive_children, primitive_prior_share=e.primitive_prior_share,
                      primitive_throttles=tuple(e.primitive_throttles), primitive_stop_speed=e.primitive_stop_speed)


def new_network(cfg: TrainConfig, parts: Parts, seed: int) -> MuZeroNet:
    import torch

    torch.manual_seed(int(seed))
    return MuZeroNet(parts.network_config)
