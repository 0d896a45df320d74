"""Built-in drivers: per-step policies that act on a :class:`~emts.envs.DrivingEnv`.

A driver sees the emts observation and, for the rule-based and shipped experts, the
simulator state (``env.vehicle``), as MetaDrive's own policies do. Actions are emitted in
emts's ``[throttle, steer]`` order, clipped to [-1, 1] (MetaDrive's IDM emits unclipped
values such as -2.01, in ``[steer, throttle]`` order).
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from emts.errors import UserError


class Driver(Protocol):
    name: str

    def reset(self, env, seed: int) -> None: ...

    def act(self, obs: np.ndarray, env) -> np.ndarray: ...


def from_metadrive_action(steer_throttle) -> np.ndarray:
    a = np.asarray(steer_throttle, dtype=np.float64).reshape(2)
    return np.clip(np.array([a[1], a[0]]), -1.0, 1.0)


class ConstantDriver:
    """Fixed ``[throttle, steer]`` (default: half throttle, straight)."""

    def __init__(self, throttle: float = 0.5, steer: float = 0.0):
        self.name = "constant"
        self.action = np.array([throttle, steer], dtype=np.float64)

    def reset(self, env, seed: int) -> None:
        pass

    def act(self, obs, env) -> np.ndarray:
        return self.action.copy()


class RandomDriver:
    """Uniform actions in [-1, 1]^2, seeded per episode."""

    def __init__(self):
        self.name = "random"
        self.rng = np.random.default_rng(0)

    def reset(self, env, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def act(self, obs, env) -> np.ndarray:
        return self.rng.uniform(-1.0, 1.0, 2)


class MetaDrivePolicyDriver:
    """Wraps a MetaDrive policy class acting on the ego vehicle (IDM, the shipped PPO expert)."""

    def __init__(self, name: str, policy_cls, protocol_attrs: dict[str, dict] | None = None, **attrs):
        self.name = name
        self.policy_cls = policy_cls
        self.attrs = attrs  # class-attribute overrides, e.g. NORMAL_SPEED, for expert variants
        self.protocol_attrs = protocol_attrs or {}  # protocol name -> further overrides (the env's protocol picks)
        self.policy = None

    def reset(self, env, seed: int) -> None:
        cls = self.policy_cls
        protocol = getattr(getattr(env, "cfg", None), "protocol", None)
        attrs = {**self.attrs, **self.protocol_attrs.get(protocol, {})}
        if attrs:
            cls = type(f"{cls.__name__}_{self.name}", (cls,), attrs)
        self.policy = cls(env.vehicle, seed)

    def act(self, obs, env) -> np.ndarray:
        return from_metadrive_action(self.policy.act())

    def speed_limited_by(self) -> str | None:
        """What limited the speed at the last action (styled experts: free, front, cut-in or
        conflict, +curve; None for policies that do not say)."""
        return getattr(self.policy, "limit", None)


#: The N=3 demonstrators of EMTS (docs/experts.md): class-attribute overrides of
#: :class:`emts.experts.policies.StyledIDMPolicy` (IDM in SI units, cut-in and conflict aware).
EXPERT_STYLES: dict[str, dict] = {
    # conservative car-follower: moderate target speed, long headway, gentle accelerations,
    # rare lane changes (only for a large gain, into big gaps), early yielding, slow cornering
    "expert-normal": dict(NORMAL_SPEED=40, TIME_HEADWAY=1.8, MIN_GAP=4.0, IDM_ACCEL=1.5, IDM_DECEL=2.5,
                          LANE_CHANGE_FREQ=100, LANE_CHANGE_SPEED_INCREASE=10, SAFE_LANE_CHANGE_DISTANCE=20,
                          SAFE_BACK_DISTANCE=20, GAP_GAIN=0.0, LATERAL_ACCEL=2.5, CONFLICT_HORIZON=2.5),
    # assertive overtaker: high target speed, short headway, hard accelerations, early and
    # frequent lane changes into small gaps, late yielding, fast cornering
    "expert-aggressive": dict(NORMAL_SPEED=70, TIME_HEADWAY=0.5, MIN_GAP=2.0, IDM_ACCEL=3.0, IDM_DECEL=4.0,
                              LANE_CHANGE_FREQ=5, LANE_CHANGE_SPEED_INCREASE=2, SAFE_LANE_CHANGE_DISTANCE=6,
                              SAFE_BACK_DISTANCE=5, GAP_GAIN=1.5, LATERAL_ACCEL=5.0, CONFLICT_HORIZON=1.5),
    # fast lane keeper: brisk target speed and medium headway, but never changes lanes
    # voluntarily (mandatory merges only): tailgates the traffic it cannot pass
    "expert-cruise": dict(NORMAL_SPEED=55, TIME_HEADWAY=1.0, MIN_GAP=3.0, IDM_ACCEL=2.5, IDM_DECEL=3.5,
                          LANE_CHANGE_FREQ=10 ** 9, LANE_CHANGE_SPEED_INCREASE=1000, SAFE_LANE_CHANGE_DISTANCE=15,
                          SAFE_BACK_DISTANCE=15, GAP_GAIN=0.0, LATERAL_ACCEL=4.0, CONFLICT_HORIZON=2.0),
}
#: Under the paper protocol (4-6 lanes, slow traffic released at reset, docs/scenarios.md) the three
#: styles are pulled further apart, so that their intention encoders propose distinguishable skills
#: (docs/experts.md, "The paper protocol"): a keep-right slow follower, a keep-left fast overtaker,
#: and a lane keeper at a middle speed that overtakes only a much slower car and stays where it went.
PAPER_STYLE_CHANGES: dict[str, dict] = {
    "expert-normal": dict(NORMAL_SPEED=30, TIME_HEADWAY=2.5, MIN_GAP=6.0, IDM_ACCEL=1.0, IDM_DECEL=2.0,
                          LANE_CHANGE_FREQ=30, LANE_CHANGE_SPEED_INCREASE=8, SAFE_LANE_CHANGE_DISTANCE=20,
                          SAFE_BACK_DISTANCE=15, PREFERRED_LANE="right"),
    "expert-aggressive": dict(NORMAL_SPEED=65, TIME_HEADWAY=0.5, MIN_GAP=2.0, IDM_ACCEL=3.0, IDM_DECEL=4.0,
                              LANE_CHANGE_FREQ=5, LANE_CHANGE_SPEED_INCREASE=2, SAFE_LANE_CHANGE_DISTANCE=8,
                              SAFE_BACK_DISTANCE=6, PREFERRED_LANE="left"),
    "expert-cruise": dict(NORMAL_SPEED=45, TIME_HEADWAY=1.2, MIN_GAP=3.0, IDM_ACCEL=2.0, IDM_DECEL=3.0,
                          LANE_CHANGE_FREQ=40, LANE_CHANGE_SPEED_INCREASE=12, SAFE_LANE_CHANGE_DISTANCE=15,
                          SAFE_BACK_DISTANCE=12, PREFERRED_LANE=None),
}
#: The three demonstrators of the shipped encoders; ``expert-ppo`` (MetaDrive's PPO expert,
#: deterministic) is available as a driver too, but crashes in most roundabout episodes.
EXPERTS = ("expert-normal", "expert-aggressive", "expert-cruise")
#: A probe, not a demonstrator: a brisk lane keeper that never changes lanes voluntarily (strict
#: ``expert-cruise``'s style under every protocol), so it only follows what is ahead in its lane.
#: Whether it meets a scenario's time limit says whether the limit asks for overtaking.
FOLLOWER_STYLE: dict = dict(EXPERT_STYLES["expert-cruise"])
BUILTIN_DRIVERS = ("idm", "ppo-expert", "random", "constant") + EXPERTS + ("expert-ppo", "follower")


def make_driver(name: str) -> Driver:
    if name == "constant":
        return ConstantDriver()
    if name == "random":
        return RandomDriver()
    if name == "idm":
        from metadrive.policy.idm_policy import IDMPolicy

        return MetaDrivePolicyDriver("idm", IDMPolicy)
    if name == "ppo-expert":
        from metadrive.policy.expert_policy import ExpertPolicy

        return MetaDrivePolicyDriver("ppo-expert", ExpertPolicy)
    if name in EXPERT_STYLES:
        from emts.experts.policies import StyledIDMPolicy

        return MetaDrivePolicyDriver(name, StyledIDMPolicy, {"paper": PAPER_STYLE_CHANGES[name]}, **EXPERT_STYLES[name])
    if name == "follower":
        from emts.experts.policies import StyledIDMPolicy

        return MetaDrivePolicyDriver(name, StyledIDMPolicy, **FOLLOWER_STYLE)
    if name == "expert-ppo":
        from emts.experts.policies import DeterministicExpertPolicy

        return MetaDrivePolicyDriver(name, DeterministicExpertPolicy)
    raise UserError(f"unknown policy {name!r}; choose a built-in driver ({', '.join(BUILTIN_DRIVERS)}) or a checkpoint path")
