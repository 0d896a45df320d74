"""MetaDrive policies behind the expert drivers (imports MetaDrive: load lazily).

:class:`StyledIDMPolicy` is MetaDrive's :class:`IDMPolicy` (IDM longitudinal control, PID
lane tracking, gap-based lane changes) with two changes that make driving styles tunable
and safe enough to demonstrate with:

* **cut-in awareness.** MetaDrive's IDM brakes only for vehicles assigned to its own lane,
  so a traffic car changing into the ego's lane is invisible until the collision (the most
  common crash measured with short headways). Here any vehicle whose centre is within
  ``CUT_IN_LATERAL`` m of the ego's lane centre (or of the lane it is steering to) and ahead
  within ``MAX_LONG_DIST`` also counts as the front vehicle.
* **overtaking trigger.** MetaDrive's IDM considers a lane change only while its own speed
  and the front car's speed both differ from ``NORMAL_SPEED`` by more than 3 km/h, and
  compares lanes by the speed of their front cars only. Here a lane change is considered
  whenever the car ahead (within ``OVERTAKE_DIST``) is slower than the target speed by more
  than ``LANE_CHANGE_SPEED_INCREASE``; a neighbouring lane wins when its expected speed (its
  front car's speed plus ``GAP_GAIN`` km/h per metre of free gap beyond ``DISTANCE_WANTED``, or
  ``MAX_SPEED`` if it is free within ``OVERTAKE_DIST``) exceeds the
  current lane's by that margin and it has ``SAFE_LANE_CHANGE_DISTANCE`` m free ahead and
  ``SAFE_BACK_DISTANCE`` m free behind. ``LANE_CHANGE_FREQ`` steps must pass between changes.

Mandatory merges (fewer lanes ahead) keep MetaDrive's logic.

:class:`DeterministicExpertPolicy` is MetaDrive's shipped PPO expert acting with its mean
action (MetaDrive's default samples from the global numpy RNG, which makes demonstrations
irreproducible).
"""

from __future__ import annotations

import numpy as np
from metadrive.policy.base_policy import BasePolicy
from metadrive.policy.idm_policy import FrontBackObjects, IDMPolicy


class StyledIDMPolicy(IDMPolicy):
    CUT_IN_LATERAL = 2.6  # m, object centre to lane centre
    OVERTAKE_DIST = 40.0  # m
    SAFE_BACK_DISTANCE = 12.0  # m
    MAX_LONG_DIST = 40.0
    GAP_GAIN = 0.0  # km/h of lane speed per metre of free gap ahead (0: compare front cars' speeds only)

    def act(self, *args, **kwargs):
        success = self.move_to_next_road()
        all_objects = self.control_object.lidar.get_surrounding_objects(self.control_object)
        try:
            if success and self.enable_lane_change:
                acc_front_obj, acc_front_dist, steering_target_lane = self.lane_change_policy(all_objects)
            else:
                so = FrontBackObjects.get_find_front_back_objs(all_objects, self.routing_target_lane,
                                                               self.control_object.position, max_distance=self.MAX_LONG_DIST)
                acc_front_obj, acc_front_dist = so.front_object(), so.front_min_distance()
                steering_target_lane = self.routing_target_lane
        except Exception:
            acc_front_obj, acc_front_dist, steering_target_lane = None, 5, self.routing_target_lane
        try:
            obj, dist = self._cut_in(all_objects, steering_target_lane)
            if obj is not None and (acc_front_obj is None or dist < acc_front_dist):
                acc_front_obj, acc_front_dist = obj, dist
        except Exception:
            pass
        steering = self.steering_control(steering_target_lane)
        acc = self.acceleration(acc_front_obj, acc_front_dist)
        action = [steering, acc]
        self.action_info["action"] = action
        return action

    def _cut_in(self, objs, target_lane):
        """Nearest vehicle ahead whose centre is within CUT_IN_LATERAL of the ego's lanes."""
        ego = self.control_object
        pos = np.asarray(ego.position)
        lanes = [ln for ln in {id(target_lane): target_lane, id(ego.lane): ego.lane}.values() if ln is not None]
        best, best_d = None, None
        for o in objs:
            if getattr(o, "lane", None) is None:
                continue
            p = np.asarray(o.position)
            if np.hypot(*(p - pos)) > self.MAX_LONG_DIST:
                continue
            for ln in lanes:
                e_long, _ = ln.local_coordinates(pos)
                o_long, o_lat = ln.local_coordinates(p)
                d = o_long - e_long
                if 0.0 < d < self.MAX_LONG_DIST and abs(o_lat) < self.CUT_IN_LATERAL and (best_d is None or d < best_d):
                    best, best_d = o, d
        return best, best_d

    def _lane_speed(self, front_obj, front_dist) -> float:
        """Speed (km/h) a lane offers: its front car's speed plus GAP_GAIN km/h per metre of free gap."""
        if front_obj is None or front_dist is None or front_dist >= self.OVERTAKE_DIST:
            return float(self.MAX_SPEED)
        return float(min(self.MAX_SPEED, front_obj.speed_km_h + self.GAP_GAIN * max(0.0, front_dist - self.DISTANCE_WANTED)))

    def lane_change_policy(self, all_objects):
        nav = self.control_object.navigation
        current_lanes = nav.current_ref_lanes
        next_lanes = nav.next_ref_lanes
        if next_lanes is not None and len(current_lanes) - len(next_lanes) > 0:
            return super().lane_change_policy(all_objects)  # mandatory merge: MetaDrive's logic
        so = FrontBackObjects.get_find_front_back_objs(all_objects, self.routing_target_lane, self.control_object.position,
                                                       self.MAX_LONG_DIST, current_lanes)
        self.available_routing_index_range = list(range(len(current_lanes)))
        self.target_speed = self.NORMAL_SPEED
        front = so.front_object() if so.has_front_object() else None
        front_speed = self._lane_speed(front, so.front_min_distance())
        if (front is not None and front_speed < self.NORMAL_SPEED - self.LANE_CHANGE_SPEED_INCREASE
                and self.overtake_timer > self.LANE_CHANGE_FREQ):
            idx = current_lanes.index(self.routing_target_lane)
            options = []
            for side, step in ((0, -1), (-1, 1)):  # left first (the overtaking side), then right
                exists = so.left_lane_exist() if side == 0 else so.right_lane_exist()
                if not exists or (idx + step) not in self.available_routing_index_range:
                    continue
                f_dist, b_dist = so.front_dist[side], so.back_dist[side]
                if f_dist < self.SAFE_LANE_CHANGE_DISTANCE or b_dist < self.SAFE_BACK_DISTANCE:
                    continue
                f_obj = so.front_objs[side]
                speed = self._lane_speed(f_obj, f_dist)
                if speed - front_speed > self.LANE_CHANGE_SPEED_INCREASE:
                    options.append((speed, f_dist, f_obj, current_lanes[idx + step]))
            if options:
                speed, f_dist, f_obj, lane = max(options, key=lambda o: (o[0], o[1]))
                return f_obj, f_dist, lane
        self.overtake_timer += 1
        return front, so.front_min_distance(), self.routing_target_lane


class DeterministicExpertPolicy(BasePolicy):
    """MetaDrive's PPO expert (lidar-state MLP, shipped weights), mean action."""

    def act(self, agent_id=None):
        from metadrive.examples import expert

        action = expert(self.control_object, deterministic=True)
        self.action_info["action"] = action
        return action
