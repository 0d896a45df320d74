"""The paper's three MetaDrive scenarios as Gymnasium environments.

* observation: MetaDrive's 5-channel 84x84 bird's-eye view (road and route, ego history,
  vehicles at t, t-5, t-10), channel-first ``uint8`` [5, 84, 84] (pixel = round(255 * value)),
  in the true ego frame (forward up, 60 m across, 1.4 px/m in every channel): MetaDrive's own
  view is rotated by twice the ego's heading, see :mod:`emts.envs.bev`.
* action: ``[throttle, steer]`` in [-1, 1] (MetaDrive itself takes ``[steer, throttle]``).
* reward: :mod:`emts.envs.reward`; every final ``info`` carries ``success``,
  ``route_completion``, ``crash``, ``out_of_road``, ``timeout`` and the episode ``return``.
* seeds: ``reset(seed=s)`` selects MetaDrive scenario ``s`` (map variant, traffic, and for the
  intersection the task). Training uses seeds ``[0, train_seeds)``; evaluation the held-out
  range starting at ``eval_seed_start``.

The MetaDrive engine is a per-process singleton: create one env per process (the
:class:`~emts.envs.vector.ProcessVectorEnv` runs many in worker processes).
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np

from emts.envs.config import SCENARIOS, EnvConfig
from emts.envs.offline import prepare_metadrive
from emts.envs.reward import (Outcome, PaperRewardTerms, PaperStepState, paper_step_terms, reward_terms,
                              total_reward)
from emts.errors import UserError

OBS_SHAPE = (5, 84, 84)
MAP_OF = {"highway": "SSSS", "roundabout": "O", "intersection": "X"}


def check_scenario(name: str) -> str:
    if name not in SCENARIOS:
        raise UserError(f"unknown scenario {name!r}; choose one of: {', '.join(SCENARIOS)}")
    return name


def metadrive_config(cfg: EnvConfig, render_3d: bool = False) -> dict[str, Any]:
    """The MetaDrive config of a scenario (shared by the emts env and the bare benchmark)."""
    spec = cfg.spec
    common = dict(
        traffic_density=cfg.density,
        horizon=None,  # the time limit is emts's (a timeout, reported as truncation)
        crash_vehicle_done=True,
        crash_object_done=True,
        out_of_road_done=True,  # with MetaDrive's on_continuous_line_done: touching a solid line ends it
        use_render=render_3d,
        log_level=50,
        random_traffic=False,  # traffic follows the seed: same seed, same episode
        # MetaDrive recycles vehicle objects across resets, and a recycled car carries Bullet state
        # (wheels, solver caches) into the next episode: the same seed then drifts by 1e-11..1e-6 m
        # depending on what the process simulated before. Fresh objects every reset make it exact.
        force_destroy=True,
        resolution_size=84,
        distance=30,
        norm_pixel=True,
    )
    if spec.train_maps is None:  # strict: one map per seed, MetaDrive's map shortcut as always
        return dict(map=spec.block_sequence, num_scenarios=cfg.eval_seed_start + cfg.eval_seeds, start_seed=0,
                    map_config=dict(lane_num=cfg.lane_range[0]), **common)
    from metadrive.component.pgblock.first_block import FirstPGBlock

    from emts.envs.traffic import block_dist_config

    lanes = cfg.lane_range
    return dict(
        block_dist_config=block_dist_config(lanes[1]),  # MetaDrive rejects blocks above 5 lanes (retrying forever)
        # a lane count other than MetaDrive's 2-3 needs the map as a block sequence (the shortcut asserts)
        map_config=dict(type="block_sequence", config=spec.block_sequence, lane_num=lanes[0]),
        num_scenarios=spec.map_seeds_needed, start_seed=0,
        traffic_mode="trigger",  # "released" placement is emts's traffic manager's (emts.envs.traffic)
        random_spawn_lane_index=False,
        agent_configs={"default_agent": dict(use_special_color=True, spawn_lane_index=(
            FirstPGBlock.NODE_1, FirstPGBlock.NODE_2, min(spec.start_lane, lanes[0] - 1)))},
        **common,
    )


def metadrive_env_class(cfg: EnvConfig):
    """The MetaDrive env class of a scenario: the ego-frame view, plus emts's map and traffic
    managers where the record asks for them (:mod:`emts.envs.traffic`)."""
    from emts.envs import metadrive_speedups
    from emts.envs.bev import ego_frame_metadrive_class

    metadrive_speedups.install()  # the same simulation, faster traffic bookkeeping
    base = ego_frame_metadrive_class()
    spec = cfg.spec
    if not spec.traffic.emts_manager:
        return base
    from emts.envs.traffic import manager_classes

    _, map_manager_cls, traffic_manager_cls = manager_classes()
    lanes, widths = cfg.lane_range, spec.lane_width_m

    class ProtocolMetaDrive(base):
        def setup_engine(self):
            super().setup_engine()
            maps = map_manager_cls()
            maps.lanes, maps.lane_width_m = lanes, widths
            traffic = traffic_manager_cls()
            traffic.spec = spec.traffic
            if cfg.clear_stuck_traffic_s is not None:  # steps of 0.1 s
                traffic.clear_stuck_after_steps = max(1, round(cfg.clear_stuck_traffic_s / 0.1))
            self.engine.update_manager("map_manager", maps)
            self.engine.update_manager("traffic_manager", traffic)

    return ProtocolMetaDrive


def route_length_middle_lane(navigation, road_network) -> float:
    """Route length summed over the middle lane of every road of the route (the authors' rule)."""
    cps = navigation.checkpoints
    total = 0.0
    for a, b in zip(cps[:-1], cps[1:]):
        lanes = road_network.graph[a][b]
        total += float(lanes[len(lanes) // 2].length)
    return total


def _heading_of(lane) -> float:
    return float(lane.heading_theta_at(lane.length / 2.0))


def _classify_turn(delta: float) -> str:
    d = (delta + math.pi) % (2 * math.pi) - math.pi
    if abs(d) < math.pi / 6:
        return "straight"
    if abs(d) > 5 * math.pi / 6:
        return "uturn"
    return "left" if d > 0 else "right"


class DrivingEnv(gym.Env):
    """One scenario; see the module docstring."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, scenario: str = "highway", config: EnvConfig | None = None, render_mode: str | None = None,
                 **overrides: Any):
        check_scenario(config.scenario if config is not None else scenario)
        from emts.config import from_dict, to_dict

        base = config if config is not None else EnvConfig(scenario=scenario)
        self.cfg: EnvConfig = from_dict(EnvConfig, {**to_dict(base), **overrides}) if overrides else base
        self.render_mode = render_mode
        self.observation_space = gym.spaces.Box(0, 255, OBS_SHAPE, dtype=np.uint8)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        self._md = None
        self._prev_action = np.zeros(2)
        self._steps = 0
        self._return = 0.0
        self._last_travelled = 0.0
        self.task = "straight"

    # -- MetaDrive plumbing -------------------------------------------------------------
    @property
    def metadrive(self):
        """The underlying MetaDrive env (created on first reset)."""
        return self._md

    @property
    def vehicle(self):
        return self._md.agent

    @property
    def traffic_cleared(self) -> int:
        """Traffic cars taken off this episode (``EnvConfig.clear_stuck_traffic_s``; 0 without it)."""
        return int(getattr(self._md.engine.traffic_manager, "cleared", 0)) if self._md is not None else 0

    def _make_metadrive(self):
        prepare_metadrive(render_3d=False)
        from metadrive.component.pgblock.intersection import InterSection

        # U-turn lanes exist only when the block is built with them (a class flag in MetaDrive).
        InterSection._enable_u_turn_flag = "X" in self.cfg.spec.block_sequence and "uturn" in self.cfg.intersection_tasks
        md = metadrive_env_class(self.cfg)(metadrive_config(self.cfg))
        md.lazy_init()  # the engine and its managers exist before the first reset (the traffic seed is set on them)
        return md

    def _draw_task(self, seed: int) -> str:
        """Strict: tasks cycle with the seed. Paper: a U-turn with the record's share, else one of
        the other tasks uniformly; drawn from the episode seed."""
        tasks = self.cfg.intersection_tasks
        share = self.cfg.spec.uturn_share
        if share is None:
            return tasks[seed % len(tasks)]
        rng = np.random.default_rng([seed, 0x7A5C])
        others = [t for t in tasks if t != "uturn"]
        if "uturn" in tasks and (not others or rng.random() < share):
            return "uturn"
        return others[int(rng.integers(len(others)))]

    def _choose_intersection_task(self, seed: int) -> None:
        """Pick the task for this seed and steer MetaDrive's navigation to its exit."""
        self.task = self._draw_task(seed)
        nav = self.vehicle.navigation
        road_network = self._md.engine.current_map.road_network
        blocks = self._md.engine.current_map.blocks
        block = blocks[-1]  # the task's turn is at the last block (an X); earlier blocks are driven through
        if len(blocks) == 2:
            entry_heading = _heading_of(self.vehicle.lane)
            uturn_dest = "->"  # the entry road, driven back out through the U-turn lane
        else:
            pre = block.pre_block_socket
            entry = road_network.get_lane((pre.positive_road.start_node, pre.positive_road.end_node, 0))
            entry_heading = float(entry.heading_theta_at(entry.length))
            uturn_dest = pre.negative_road.end_node
        exits = {}
        for sock in block.get_socket_list():
            lane = road_network.get_lane((sock.positive_road.start_node, sock.positive_road.end_node, 0))
            exits[_classify_turn(_heading_of(lane) - entry_heading)] = sock.positive_road.end_node
        if "uturn" in self.cfg.intersection_tasks:
            exits["uturn"] = uturn_dest
        dest = exits.get(self.task)
        if dest is None:
            raise RuntimeError(f"intersection map has no exit for task {self.task!r}: {sorted(exits)}")
        nav.set_route(self.vehicle.lane_index, dest)
        self._last_travelled = 0.0

    def _observe(self) -> np.ndarray:
        agent_id, vehicle = next(iter(self._md.agents.items()))
        return self._md.observations[agent_id].observe(vehicle)

    def _obs(self, o: np.ndarray) -> np.ndarray:
        # HWC float [0, 1] -> CHW uint8; one pass, no intermediate float copies kept.
        return np.ascontiguousarray((o * 255.0 + 0.5).astype(np.uint8).transpose(2, 0, 1))

    # -- Gymnasium API ------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is None:
            seed = int(self.np_random.integers(0, self.cfg.train_seeds))
        limit = self.cfg.eval_seed_start + self.cfg.eval_seeds
        if not 0 <= seed < limit:
            raise UserError(f"seed {seed} is outside the scenario range [0, {limit})")
        if self._md is None:
            self._md = self._make_metadrive()
        else:
            # MetaDrive draws the first frame's ego-history channel before clearing the previous
            # episode's positions; clear them first so equal seeds give equal episodes.
            for ob in self._md.observations.values():
                if hasattr(ob, "stack_past_pos"):
                    ob.stack_past_pos.clear()
        spec = self.cfg.spec
        self.map_seed = self.cfg.map_seed(int(seed))
        traffic = self._md.engine.traffic_manager
        if hasattr(traffic, "episode_seed"):
            traffic.episode_seed = int(seed)  # the map comes from the map seed, the traffic from the episode
        o, _ = self._md.reset(seed=self.map_seed)
        self.seed_used = int(seed)
        if self.cfg.scenario == "intersection":
            self._choose_intersection_task(seed)
            o = self._observe()
        self._prev_action = np.zeros(2)
        self._steps = 0
        self._return = 0.0
        self._decision_return = 0.0
        self._prev_speed = float(self.vehicle.speed)
        self._prev_accel = 0.0
        nav = self.vehicle.navigation
        self._last_travelled = float(nav.travelled_length)
        road_network = self._md.engine.current_map.road_network
        self.route_length = (route_length_middle_lane(nav, road_network) if spec.time_limit == "decisions"
                             else float(nav.total_length))
        if self.task == "uturn":
            self.route_length += spec.uturn_extra_m
        self.max_steps = self.cfg.max_steps(self.route_length)
        lanes = len(road_network.graph[nav.checkpoints[0]][nav.checkpoints[1]])
        return self._obs(o), {"seed": self.seed_used, "task": self.task, "scenario": self.cfg.scenario,
                              "protocol": self.cfg.protocol, "map_seed": self.map_seed, "lanes": lanes,
                              "route_length_m": self.route_length, "time_limit": self.max_steps,
                              "speed_mps": float(self.vehicle.speed), **self.progress_info()}

    def step(self, action):
        if self._md is None:
            raise RuntimeError("call reset() before step()")
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(2), -1.0, 1.0)
        o, _, md_terminated, _, md_info = self._md.step([a[1], a[0]])
        self._steps += 1
        nav = self.vehicle.navigation
        travelled = float(nav.travelled_length)
        progress = travelled - self._last_travelled
        self._last_travelled = travelled
        success = bool(md_info.get("arrive_dest", False))
        crash = bool(md_info.get("crash_vehicle", False) or md_info.get("crash_object", False)
                     or md_info.get("crash_building", False) or md_info.get("crash_sidewalk", False)
                     or md_info.get("crash_human", False) or md_info.get("crash", False))
        out_of_road = bool(md_info.get("out_of_road", False))
        terminated = bool(md_terminated or success or crash or out_of_road)
        timeout = (not terminated) and self._steps >= self.max_steps
        outcome = Outcome(success, crash and not success, out_of_road and not success, timeout)
        if self.cfg.spec.reward == "paper":
            terms = self._paper_terms(progress, outcome)
            r = float(sum(terms))
            self._decision_return += r
            if self._steps % self.cfg.spec.decision_steps == 0:
                self._decision_return = 0.0
        else:
            terms = reward_terms(self.cfg.reward, progress, float(self.vehicle.speed_km_h), a, self._prev_action, outcome)
            r = total_reward(self.cfg.reward, terms)
        self._prev_action = a
        self._return += r
        info = {
            "success": outcome.success, "crash": outcome.crash, "out_of_road": outcome.out_of_road,
            "timeout": timeout, **self.progress_info(),
            "speed_kmh": float(self.vehicle.speed_km_h), "speed_mps": float(self.vehicle.speed), "reward_terms": terms._asdict(),
            "steps": self._steps, "return": self._return, "seed": self.seed_used, "task": self.task,
        }
        return self._obs(o), float(r), terminated, timeout, info

    def _paper_terms(self, progress_m: float, outcome: Outcome) -> PaperRewardTerms:
        """The authors' terms at this 0.1 s step (:func:`emts.envs.reward.paper_step_terms`)."""
        spec = self.cfg.spec
        v = self.vehicle
        speed = float(v.speed)
        accel = (speed - self._prev_speed) / 0.1
        jerk = abs(accel - self._prev_accel) / 0.1
        self._prev_speed, self._prev_accel = speed, accel
        lane = v.lane
        long, lat = lane.local_coordinates(v.position)
        heading_error = float((v.heading_theta - lane.heading_theta_at(long) + math.pi) % (2 * math.pi) - math.pi)
        decision_end = self._steps % spec.decision_steps == 0
        state = PaperStepState(progress_m=progress_m, lateral_offset_m=float(lat), lane_width_m=float(lane.width_at(long)),
                               heading_error_rad=heading_error, jerk=jerk, speed_mps=speed,
                               on_broken_line=bool(v.on_broken_line) and decision_end,
                               decisions_left=max(0, self.max_steps - self._steps) // spec.decision_steps)
        return paper_step_terms(spec.paper_reward, spec.avg_speed_mps, spec.decision_steps, state, outcome,
                                self._decision_return)

    def progress_info(self) -> dict[str, float]:
        """``time_left`` (fraction of the time limit) and ``route_completion`` now, as in ``info``."""
        if self._md is None:
            return {"time_left": 1.0, "route_completion": 0.0}
        return {"time_left": max(0.0, 1.0 - self._steps / self.max_steps),
                "route_completion": float(np.clip(self.vehicle.navigation.route_completion, 0.0, 1.0))}

    def render(self):
        if self.render_mode != "rgb_array" or self._md is None:
            return None
        o = self._observe()
        return (o[..., :3] * 255).astype(np.uint8)

    def close(self):
        if self._md is not None:
            self._md.close()
            self._md = None


def make_env(scenario: str, config: EnvConfig | None = None, **overrides: Any) -> DrivingEnv:
    """Build a scenario env; ``config`` (an EnvConfig) wins over ``scenario``."""
    if config is not None:
        return DrivingEnv(config=config, **overrides)
    return DrivingEnv(scenario=check_scenario(scenario), **overrides)


def register_envs() -> None:
    """``emts/<scenario>-v0`` (the strict protocol) and ``emts/<scenario>-paper-v0``."""
    for name in SCENARIOS:
        for env_id, protocol in ((f"emts/{name}-v0", "strict"), (f"emts/{name}-paper-v0", "paper")):
            if env_id not in gym.registry:
                gym.register(id=env_id, entry_point="emts.envs.scenarios:DrivingEnv",
                             kwargs={"scenario": name, "protocol": protocol}, disable_env_checker=True)
