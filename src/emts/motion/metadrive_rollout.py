"""Open-loop execution of ``[throttle, steer]`` sequences on MetaDrive's default vehicle.

Used to calibrate :mod:`emts.motion.bicycle` (``emts skills calibrate``) and to check decoded
skills in the simulator (``emts skills eval --sim``). One :class:`MetaDriveRollouts` holds one
MetaDrive engine (one per process): a straight, empty multi-lane road ("S" blocks, no traffic),
on which each trial teleports the ego to a fixed pose, sets its speed directly (no run-up)
and zero yaw rate, drives one straight warm-up step, then executes the actions without
feedback; states are reported in the frame of the pose after the warm-up step.

MetaDrive facts this relies on (0.4.3, measured): one ``env.step`` is
``physics_world_step_size * decision_repeat = 0.02 s * 5 = 0.1 s``; the action is
``[steering, acceleration]`` clipped to [-1, 1]; the default vehicle draws its engine force
from U(750, 850) N and its brake force from U(80, 180) per scenario seed, so the response to
a given throttle differs between seeds unless ``pin_dynamics`` fixes them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from emts.errors import SimulatorError

#: Mid-range values of MetaDrive's default-vehicle parameter space (``pg_space.BASE_VEHICLE``).
PINNED_DEFAULT_DYNAMICS = {"max_engine_force": 800.0, "max_brake_force": 130.0}
WARMUP_THROTTLE = 1e-4  # engine on (no rolling-friction brake), ~0 acceleration


@dataclass
class Trial:
    """One open-loop run. ``states`` is ``[T+1, 4]`` = ``[x, y, theta, v]`` in the start frame
    (start pose at the origin, heading 0), including the initial state; ``valid`` is False when
    the ego left the drivable surface (kerb contact, off road), which corrupts the dynamics."""

    actions: np.ndarray
    states: np.ndarray
    valid: bool
    engine_force: float
    brake_force: float


class MetaDriveRollouts:
    """A MetaDrive engine dedicated to open-loop trials. Close it (or use ``with``) when done."""

    def __init__(self, seed: int = 0, num_scenarios: int = 50, pin_dynamics: dict | None = None,
                 lane_num: int = 5, blocks: str = "SSSSSS") -> None:
        from emts.envs.offline import prepare_metadrive

        prepare_metadrive()
        try:
            from metadrive.envs import MetaDriveEnv
        except ImportError as exc:  # pragma: no cover - dependency missing
            raise SimulatorError(f"MetaDrive is not importable ({exc}); install metadrive-simulator") from None
        self.seed0 = int(seed)
        self.num_scenarios = int(num_scenarios)
        self.pin_dynamics = dict(pin_dynamics) if pin_dynamics else None
        config = dict(
            traffic_density=0.0, accident_prob=0.0, use_render=False, log_level=50,
            num_scenarios=self.num_scenarios, start_seed=self.seed0, horizon=None,
            out_of_road_done=False, crash_vehicle_done=False, crash_object_done=False,
            on_continuous_line_done=False,
        )
        config["map_config"] = {"type": "block_sequence", "config": blocks, "lane_num": lane_num, "lane_width": 3.5}
        self.env = MetaDriveEnv(config)
        self._scenario = -1
        self._origin = None
        self.next_scenario()

    # -- scenario handling ---------------------------------------------------------------
    def next_scenario(self) -> None:
        """Reset to the next scenario seed (a fresh draw of the vehicle's engine/brake force)."""
        self._scenario = (self._scenario + 1) % self.num_scenarios
        self.env.reset(seed=self.seed0 + self._scenario)
        agent = self.env.agent
        if self.pin_dynamics:
            agent.config.update(self.pin_dynamics, allow_add_new_key=False)
        # Let the suspension settle after spawning (the chassis drops ~6 cm).
        for _ in range(5):
            self.env.step([0.0, -1.0])
        lanes = self.env.current_map.road_network.get_all_lanes()
        # Middle of the road, 30 m in: the trials run along +x from here.
        y_mid = float(np.median([lane.position(lane.length / 2, 0)[1] for lane in lanes]))
        self._origin = (30.0, y_mid)
        self._z0 = float(agent.origin.getZ())

    @property
    def dynamics(self) -> dict:
        return dict(self.env.agent.get_dynamics_parameters())

    def _place(self, v0: float) -> None:
        from panda3d.core import Vec3

        agent = self.env.agent
        agent.set_position(self._origin)
        agent.set_heading_theta(0.0)
        agent.set_velocity([1.0, 0.0], float(v0))
        agent.body.setAngularVelocity(Vec3(0.0, 0.0, 0.0))

    def _read(self) -> tuple[float, float, float, float]:
        agent = self.env.agent
        x, y = agent.position
        return float(x), float(y), float(agent.heading_theta), float(agent.speed)

    def run(self, v0: float, actions: np.ndarray) -> Trial:
        """Execute ``actions`` ``[T, 2]`` (emts order ``[throttle, steer]``) from speed ``v0`` m/s."""
        actions = np.clip(np.asarray(actions, dtype=np.float64), -1.0, 1.0)
        # A teleport takes effect in Bullet one physics sub-step late (the first 0.02 s after
        # ``set_position`` does not move the chassis), so the trial starts after one warm-up
        # step: straight, zero yaw rate, and a vanishing throttle (exactly 0 would coast-brake).
        self._place(v0)
        self.env.step([0.0, WARMUP_THROTTLE])
        agent = self.env.agent
        raw = [self._read()]
        valid = True
        for thr, steer in actions:
            _, _, _, _, info = self.env.step([float(steer), float(thr)])  # MetaDrive: [steering, acceleration]
            raw.append(self._read())
            if info.get("crash_sidewalk") or info.get("crash_building") or info.get("out_of_road") \
                    or abs(float(agent.origin.getZ()) - self._z0) > 0.05:
                valid = False
        raw = np.asarray(raw)
        x0, y0, th0 = raw[0, 0], raw[0, 1], raw[0, 2]
        c, s = math.cos(-th0), math.sin(-th0)
        dx, dy = raw[:, 0] - x0, raw[:, 1] - y0
        states = np.stack([c * dx - s * dy, s * dx + c * dy,
                           np.unwrap(raw[:, 2]) - th0, raw[:, 3]], axis=-1)
        dyn = self.dynamics
        return Trial(actions=actions.astype(np.float32), states=states.astype(np.float32), valid=valid,
                     engine_force=float(dyn["max_engine_force"]), brake_force=float(dyn["max_brake_force"]))

    def close(self) -> None:
        if self.env is not None:
            self.env.close()
            self.env = None

    def __enter__(self) -> "MetaDriveRollouts":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
