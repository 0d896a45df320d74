"""The one observation structure: what the agent sees at a decision, from the env boundary
through the actor, the replay and the unroll batch to the network.

``Observation`` holds every network input as a batched array (numpy or torch; shapes for B
decisions):

* ``image``    [B, C, H, W] uint8: the bird's-eye view (the toy task: its state bands);
* ``speed``    [B] float32: ego speed in m/s (networks with ``speed_input``);
* ``progress`` [B, 2] float32: [time left / time limit, route left] in [0, 1] (``progress_input``).

Built from an env step's ``(obs, info)`` by :func:`from_env` -- the only place that reads these
inputs out of ``info``. The replay stores an optional input only when the network reads it
(``INPUTS``: its config flag, its stored shape and dtype), so a bird's-eye view stays the bulk
of a stored decision.

To add an input: the env puts it into ``info`` (or the observation), a field and an ``INPUTS``
entry here, and its features in ``emts.networks.muzero.EXTRA_INPUTS`` (one line).
"""

from __future__ import annotations

from typing import Any, Mapping, NamedTuple

import numpy as np


class Observation(NamedTuple):
    image: Any  # [B, C, H, W] uint8
    speed: Any = None  # [B] float32 m/s (None: not carried)
    progress: Any = None  # [B, 2] float32 (None: not carried)


class InputSpec(NamedTuple):
    flag: str  # NetworkConfig flag that makes the network read it
    shape: tuple[int, ...]  # per decision
    dtype: Any
    replay_key: str  # name of the replay field that stores it


# the inputs besides the image, in Observation order
INPUTS: dict[str, InputSpec] = {
    "speed": InputSpec("speed_input", (), np.float32, "speed"),
    "progress": InputSpec("progress_input", (2,), np.float32, "progress"),
}
IMAGE_REPLAY_KEY = "obs"  # the image's replay field (its name since the first replay format)


def progress_of(info: Mapping) -> np.ndarray:
    """``[time left / time limit, route left]`` (float32 [2], both in [0, 1]) from an env info
    dict. Why: the time limit ends an episode as a failure, and a value that cannot see the
    clock cannot tell standing still early from standing still with the limit a few seconds
    away (Pardo et al. 2018, "Time limits in RL")."""
    time_left = float(np.clip(info.get("time_left", 1.0), 0.0, 1.0))
    route_left = 1.0 - float(np.clip(info.get("route_completion", 0.0), 0.0, 1.0))
    return np.array([time_left, route_left], np.float32)


def from_env(obs: np.ndarray, info: Mapping) -> Observation:
    """One decision's observation (unbatched: image [C, H, W], speed [], progress [2]) from an
    env's ``(obs, info)`` after ``reset`` or a step."""
    return Observation(obs, np.float32(info.get("speed_mps", 0.0)), progress_of(info))


def stack(items: list[Observation]) -> Observation:
    """B unbatched observations -> one batched Observation (fields None stay None)."""
    return Observation(*(None if getattr(items[0], f) is None else np.stack([getattr(o, f) for o in items])
                         for f in Observation._fields))


def concat(parts: list[Observation]) -> Observation:
    """Batched observations joined along the batch axis; a field carried by some parts only is dropped."""
    return Observation(*(None if any(getattr(p, f) is None for p in parts)
                         else np.concatenate([getattr(p, f) for p in parts]) for f in Observation._fields))


def take(obs: Observation, idx) -> Observation:
    """Rows ``idx`` of a batched Observation."""
    return Observation(*(None if x is None else x[idx] for x in obs))


def to_torch(obs: Observation) -> Observation:
    import torch

    return Observation(*(None if x is None else torch.as_tensor(np.ascontiguousarray(x)) for x in obs))


def batched(image: np.ndarray, speed=None, progress=None) -> Observation:
    """A batched Observation from arrays (speed [B] and progress [B, 2] as float32 when given)."""
    return Observation(np.ascontiguousarray(image), None if speed is None else np.asarray(speed, np.float32),
                       None if progress is None else np.asarray(progress, np.float32))


def stored_inputs(network_config) -> tuple[str, ...]:
    """The optional inputs a network reads (and the replay therefore stores)."""
    return tuple(name for name, spec in INPUTS.items() if getattr(network_config, spec.flag))


def replay_fields(image_shape: tuple[int, ...], inputs: tuple[str, ...]) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """Replay fields of one decision's observation: the image and the stored optional inputs."""
    out = {IMAGE_REPLAY_KEY: (tuple(image_shape), np.dtype(np.uint8))}
    for name in inputs:
        spec = INPUTS[name]
        out[spec.replay_key] = (spec.shape, np.dtype(spec.dtype))
    return out


def from_replay(data: Mapping[str, np.ndarray], idx) -> Observation:
    """The observations at flat replay positions ``idx`` (inputs not stored are None)."""
    extra = {name: data[spec.replay_key][idx] if spec.replay_key in data else None for name, spec in INPUTS.items()}
    return Observation(data[IMAGE_REPLAY_KEY][idx], **extra)


def to_replay(obs: Observation, inputs: tuple[str, ...]) -> dict[str, Any]:
    """One decision's replay fields of an unbatched Observation."""
    out = {IMAGE_REPLAY_KEY: obs.image}
    for name in inputs:
        out[INPUTS[name].replay_key] = getattr(obs, name)
    return out
