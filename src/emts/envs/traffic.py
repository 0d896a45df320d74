"""emts's own MetaDrive managers for the paper protocol (stock MetaDrive 0.4.3, no fork).

* :class:`ProtocolMapManager`: lane count and lane width drawn per map seed from the record's
  ranges (MetaDrive's own ``random_lane_num`` only spans 2-3 lanes).
* :class:`ProtocolTrafficManager`: traffic drawn from the *episode* seed (the map comes from the
  map seed, so ten maps still give varied traffic), with a per-block density offset, and either
  MetaDrive's trigger mode or the authors' placement: cars only on the blocks near the start,
  all moving from the first step, each with a slow IDM (:class:`SlowIDMPolicy`); optionally it
  takes off cars that collided and then stood (``EnvConfig.clear_stuck_traffic_s``; never by default).

Built lazily (importing MetaDrive needs :func:`emts.envs.offline.prepare_metadrive` first).
"""

from __future__ import annotations

import math

import numpy as np


#: Below this speed a collided car counts as standing (``EnvConfig.clear_stuck_traffic_s``).
STUCK_KMH = 2.0


def lane_target_speed_kmh(lane_index: int, lanes: int, speed_kmh: float, spread_kmh: float) -> float:
    """Target speed of a car in ``lane_index`` (0 = MetaDrive's leftmost): the left lane gets
    ``speed + spread``, the right lane ``speed - spread``, linear in between."""
    if lanes <= 1:
        return float(speed_kmh)
    return float(speed_kmh + spread_kmh * (1.0 - 2.0 * lane_index / (lanes - 1)))


def _classes():
    from metadrive.component.map.pg_map import PGMap
    from metadrive.manager.base_manager import BaseManager
    from metadrive.manager.pg_map_manager import PGMapManager
    from metadrive.manager.traffic_manager import BlockVehicles, PGTrafficManager
    from metadrive.policy.idm_policy import IDMPolicy

    class SlowIDMPolicy(IDMPolicy):
        """MetaDrive's IDM with a per-car target speed and a configurable lane-change timer."""

        def __init__(self, control_object, random_seed, target_kmh: float, lane_change_every: int):
            self.LANE_CHANGE_FREQ = int(lane_change_every)  # read by IDMPolicy.__init__ and reset()
            super().__init__(control_object=control_object, random_seed=random_seed)
            self.NORMAL_SPEED = float(target_kmh)  # IDMPolicy resets target_speed to NORMAL_SPEED
            self.target_speed = self.NORMAL_SPEED

    class ProtocolMapManager(PGMapManager):
        lanes = (3, 3)
        lane_width_m = (3.5, 3.5)

        def add_random_to_map(self, map_config):
            # self.np_random is seeded by the engine's global seed (= the map seed): same map seed,
            # same lanes. Width first, then count, in a fixed order.
            lo, hi = self.lane_width_m
            map_config[PGMap.LANE_WIDTH] = float(lo + self.np_random.rand() * (hi - lo))
            map_config[PGMap.LANE_NUM] = int(self.np_random.randint(self.lanes[0], self.lanes[1] + 1))
            return map_config

    class ProtocolTrafficManager(PGTrafficManager):
        spec = None  # TrafficSpec, set by the env before the engine starts
        episode_seed = 0  # set by the env before every reset

        clear_stuck_after_steps = None  # int: take off a car that collided and then stood this many steps

        def reset(self):
            BaseManager.seed(self, int(self.episode_seed))  # the episode's traffic, not the map's
            super().reset()
            self._collided: set = set()  # cars that touched another car (or the ego) this episode
            self._standing_steps: dict = {}  # collided car -> consecutive steps below STUCK_KMH
            self.cleared = 0  # cars taken off this episode

        def after_step(self, *args, **kwargs):
            out = super().after_step(*args, **kwargs)
            if self.clear_stuck_after_steps is not None:
                self._clear_stuck()
            return out

        def _clear_stuck(self) -> None:
            """MetaDrive never removes a car that crashed: in trigger mode two cars that collide in
            a junction stand there for the rest of the episode and the lanes behind them jam
            (docs/scenarios.md). A car that collided and then stood for the set time goes."""
            gone = []
            for v in self._traffic_vehicles:
                if getattr(v, "crash_vehicle", False):
                    self._collided.add(v.id)
                if v.id in self._collided and v.speed_km_h < STUCK_KMH:
                    n = self._standing_steps.get(v.id, 0) + 1
                    self._standing_steps[v.id] = n
                    if n >= self.clear_stuck_after_steps:
                        gone.append(v)
                else:
                    self._standing_steps.pop(v.id, None)
            for v in gone:
                self.clear_objects([v.id])
                self._traffic_vehicles.remove(v)
                self._standing_steps.pop(v.id, None)
                self.cleared += 1

        def seed(self, random_seed):
            pass  # the engine seeds managers with the map seed; traffic follows the episode seed

        def _block_density(self, block) -> float:
            offset = dict(self.spec.block_density_offset).get(block.ID, 0.0)
            return max(0.0, self.density + offset)

        def _spawn_point(self):
            ego = self.engine.global_config["agent_configs"]["default_agent"]
            lane = self.current_map.road_network.get_lane(ego["spawn_lane_index"])
            return np.asarray(lane.position(0.0, 0.0))

        def _create_vehicles_once(self, map, traffic_density: float) -> None:
            spec = self.spec
            released = spec.mode == "released"
            start = self._spawn_point() if released else None
            for block in map.blocks[1:]:
                trigger_lanes = block.get_intermediate_spawn_lanes()
                if released:  # the authors' placement: only blocks whose lanes start near the ego
                    near = min(float(np.linalg.norm(np.asarray(lane.position(0.0, 0.0)) - start))
                               for lanes in trigger_lanes for lane in lanes)
                    if near > spec.release_range_m:
                        continue
                proposals = [c for lanes in trigger_lanes for lane in lanes for c in self._propose_vehicle_configs(lane)]
                total_length = sum(lane.length for lanes in trigger_lanes for lane in lanes)
                count = int(math.floor(math.floor(total_length / self.VEHICLE_GAP) * self._block_density(block)))
                self.np_random.shuffle(proposals)
                names = []
                for v_config in proposals[:min(count, len(proposals))]:
                    vehicle_type = self.random_vehicle_type()
                    v_config.update(self.engine.global_config["traffic_vehicle_config"])
                    v = self.spawn_object(vehicle_type, vehicle_config=v_config)
                    seed = self.generate_seed()
                    if spec.speed_kmh is None:
                        self.add_policy(v.id, IDMPolicy, v, seed)
                    else:
                        lane_index = v_config["spawn_lane_index"]
                        n = len(self.current_map.road_network.graph[lane_index[0]][lane_index[1]])
                        target = lane_target_speed_kmh(lane_index[2], n, spec.speed_kmh, spec.speed_spread_kmh)
                        self.add_policy(v.id, SlowIDMPolicy, v, seed, target, spec.lane_change_every_steps or 50)
                    names.append(v.name)
                if released:
                    self._traffic_vehicles += list(self.get_objects(names).values())
                else:
                    self.block_triggered_vehicles.append(BlockVehicles(block.pre_block_socket.positive_road, names))
            self.block_triggered_vehicles.reverse()

    return SlowIDMPolicy, ProtocolMapManager, ProtocolTrafficManager


_CACHE: dict = {}


def block_dist_config(max_lanes: int):
    """MetaDrive's block distribution with the lane cap raised to ``max_lanes``: its map generator
    retries a block whose lane count is above ``MAX_LANE_NUM`` (5) forever."""
    key = ("dist", max_lanes)
    if key not in _CACHE:
        from metadrive.component.algorithm.blocks_prob_dist import PGBlockDistConfig

        _CACHE[key] = type("ProtocolBlockDistConfig", (PGBlockDistConfig,),
                           {"MAX_LANE_NUM": max(PGBlockDistConfig.MAX_LANE_NUM, int(max_lanes))})
    return _CACHE[key]


def manager_classes():
    """``(SlowIDMPolicy, ProtocolMapManager, ProtocolTrafficManager)``, built once per process."""
    if "classes" not in _CACHE:
        _CACHE["classes"] = _classes()
    return _CACHE["classes"]
