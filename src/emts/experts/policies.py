"""MetaDrive policies behind the expert drivers (imports MetaDrive: load lazily).

:class:`StyledIDMPolicy` is MetaDrive's :class:`IDMPolicy` (IDM longitudinal control, PID
lane tracking, gap-based lane changes) with changes that make driving styles tunable and safe
enough to demonstrate with (all measured to matter, see docs/experts.md):

* **cut-in awareness.** MetaDrive's IDM brakes only for vehicles assigned to its own lane,
  so a traffic car changing into the ego's lane is invisible until the collision (the most
  common crash measured with short headways). Here any vehicle whose centre is within
  ``CUT_IN_LATERAL`` m of the ego's lane centre (or of the lane it is steering to), or will be
  within ``CUT_IN_LOOKAHEAD`` s at its lateral speed, and ahead within ``MAX_LONG_DIST`` (or
  beside the ego, up to ``CUT_IN_ALONGSIDE`` m behind) also counts as the front vehicle.
* **conflicts.** A predicted conflict (another vehicle at constant velocity within
  ``CONFLICT_LATERAL`` x ``CONFLICT_LONGITUDINAL`` m of the ego's predicted position along its
  path within ``CONFLICT_HORIZON`` s: merges, crossings) is braked for as a standing obstacle.
* **SI units and curves.** Longitudinal control is IDM in SI units (:meth:`_idm`), and the target
  speed is capped ahead of curves by ``sqrt(LATERAL_ACCEL * radius)``.
* **overtaking trigger.** MetaDrive's IDM considers a lane change only while its own speed
  and the front car's speed both differ from ``NORMAL_SPEED`` by more than 3 km/h, and
  compares lanes by the speed of their front cars only. Here a lane change is considered
  whenever the car ahead (within ``OVERTAKE_DIST``) is slower than the target speed by more
  than ``LANE_CHANGE_SPEED_INCREASE``; a neighbouring lane wins when its expected speed (its
  front car's speed plus ``GAP_GAIN`` km/h per metre of free gap beyond 10 m, or
  ``MAX_SPEED`` if it is free within ``OVERTAKE_DIST``) exceeds the current lane's by that
  margin and it has ``SAFE_LANE_CHANGE_DISTANCE`` m free ahead and ``SAFE_BACK_DISTANCE`` m free
  behind. ``LANE_CHANGE_FREQ`` steps must pass between changes. Mandatory merges (fewer lanes
  ahead) keep MetaDrive's logic.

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
    CUT_IN_LOOKAHEAD = 1.0  # s, a car drifting towards the ego's lane counts when it would be inside by then
    CUT_IN_ALONGSIDE = 3.0  # m, ... even when it is up to this far behind the ego's centre (beside it)
    OVERTAKE_DIST = 40.0  # m
    SAFE_BACK_DISTANCE = 12.0  # m
    MAX_LONG_DIST = 40.0
    LATERAL_ACCEL = 2.5  # m/s^2 allowed in curves (target speed <= sqrt(LATERAL_ACCEL * radius))
    CONFLICT_HORIZON = 2.0  # s; 0 turns the conflict check off
    CONFLICT_LATERAL = 2.3  # m, centre offset across the ego's path that counts as a conflict
    CONFLICT_LONGITUDINAL = 5.0  # m, ... and along it
    IDM_ACCEL = 2.0  # m/s^2, IDM maximum acceleration
    IDM_DECEL = 3.0  # m/s^2, IDM comfortable deceleration
    TIME_HEADWAY = 1.5  # s
    MIN_GAP = 2.5  # m, bumper to bumper at standstill
    THROTTLE_ACCEL = 3.0  # m/s^2 given by full throttle (about MetaDrive's default car at low speed)
    BRAKE_DECEL = 5.0  # m/s^2 given by full brake
    GAP_GAIN = 0.0  # km/h of lane speed per metre of free gap ahead (0: compare front cars' speeds only)
    PREFERRED_LANE = None  # "left" / "right": drift one lane that way whenever it is safe and not slower; None: stay
    CURVE_LOOKAHEAD = 120.0  # m: no move onto an edge lane this close to a curve (the edge lines are continuous)

    def act(self, *args, **kwargs):
        self.target_speed = self.NORMAL_SPEED  # lane_change_policy may lower it (creep), curves cap it below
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
        ego = self.control_object
        front_v = None
        self.limit = "front" if acc_front_obj is not None else "free"  # what limits the speed (for diagnostics)
        if acc_front_obj is not None:
            front_v = float(np.dot(np.asarray(acc_front_obj.velocity), np.asarray(ego.heading)))
        try:
            obj, dist = self._cut_in(all_objects, steering_target_lane)
            if obj is not None and (acc_front_obj is None or dist < acc_front_dist):
                acc_front_obj, acc_front_dist = obj, dist
                front_v = float(np.dot(np.asarray(obj.velocity), np.asarray(ego.heading)))
                self.limit = "cut-in"
        except Exception:
            pass
        try:
            dist = self._conflict(all_objects, steering_target_lane)
            if dist is not None and (acc_front_obj is None or dist < acc_front_dist):
                acc_front_obj, acc_front_dist, front_v = True, dist, 0.0  # a conflict point: brake for it
                self.limit = "conflict"
        except Exception:
            pass
        try:
            curve_kmh = self._curve_speed(steering_target_lane)
        except Exception:
            curve_kmh = self.MAX_SPEED
        if curve_kmh < self.target_speed:
            self.target_speed = curve_kmh
            self.limit += "+curve"
        steering = self.steering_control(steering_target_lane)
        acc = self._idm(acc_front_dist if acc_front_obj is not None else None, front_v)
        action = [steering, acc]
        self.action_info["action"] = action
        return action

    def _idm(self, front_dist, front_v) -> float:
        """IDM in SI units, mapped to throttle/brake in [-1, 1].

        MetaDrive's IDM mixes km/h into its desired gap (``v_kmh * TIME_WANTED`` metres and an
        approach term in km/h^2), which makes it brake for slow cars 50+ m ahead; styles are
        easier to tune in SI: ``a = A (1 - (v/v0)^4 - (s*/s)^2)``,
        ``s* = MIN_GAP + v T + v (v - v_f) / (2 sqrt(A B))``, ``s`` the bumper-to-bumper gap
        (centre distance minus one car length).
        """
        ego = self.control_object
        v = max(float(ego.speed), 0.0)
        v0 = max(float(self.target_speed), 1.0) / 3.6
        a_max, b = self.IDM_ACCEL, self.IDM_DECEL
        acc = a_max * (1.0 - (v / v0) ** 4)
        if front_dist is not None and not self.disable_idm_deceleration:
            vf = v if front_v is None else front_v
            gap = max(float(front_dist) - 4.5, 0.1)
            s_star = self.MIN_GAP + max(0.0, v * self.TIME_HEADWAY + v * (v - vf) / (2.0 * np.sqrt(a_max * b)))
            acc -= a_max * (s_star / gap) ** 2
        return float(acc / self.THROTTLE_ACCEL if acc >= 0 else acc / self.BRAKE_DECEL)

    def _lanes_ahead(self, lane):
        """The lane and its successor on the route (the next road's lane it connects to)."""
        out = [lane]
        nxt = self.control_object.navigation.next_ref_lanes
        if nxt:
            succ = [ln for ln in nxt if lane.is_previous_lane_of(ln)]
            out.append(succ[0] if succ else nxt[min(lane.index[-1], len(nxt) - 1)])
        return out

    def _curve_speed(self, lane) -> float:
        """Speed (km/h) that lets the ego brake (at IDM_DECEL) to sqrt(LATERAL_ACCEL * R) before each curve ahead."""
        ego = self.control_object
        long, _ = lane.local_coordinates(ego.position)
        limit = float(self.MAX_SPEED) / 3.6
        dist = 0.0
        for i, ln in enumerate(self._lanes_ahead(lane)):
            radius = getattr(ln, "radius", None)
            if radius:
                v_c = np.sqrt(self.LATERAL_ACCEL * max(float(radius), 1.0))
                limit = min(limit, np.sqrt(v_c ** 2 + 2.0 * self.IDM_DECEL * max(dist, 0.0)))
            dist += ln.length - (long if i == 0 else 0.0)
        return float(limit * 3.6)

    def _conflict(self, objs, lane):
        """Distance (m, along the ego's path) to the first predicted conflict with another vehicle.

        The ego moves along its lane (and the next one) at max(speed, 3 m/s); other vehicles at
        constant velocity. A conflict is a predicted centre offset within CONFLICT_LATERAL across and
        CONFLICT_LONGITUDINAL along the ego's path, within
        CONFLICT_HORIZON s; vehicles behind the ego in its own lane are ignored (they must yield).
        """
        if self.CONFLICT_HORIZON <= 0:
            return None
        ego = self.control_object
        pos = np.asarray(ego.position)
        hd = np.asarray(ego.heading)
        others = []
        for o in objs:
            if getattr(o, "lane", None) is None:
                continue
            rel = np.asarray(o.position) - pos
            if np.hypot(*rel) > 40.0 or (float(rel @ hd) < -1.0 and o.lane is ego.lane):
                continue
            others.append((np.asarray(o.position), np.asarray(o.velocity)))
        if not others:
            return None
        lanes = self._lanes_ahead(lane)
        long0, _ = lanes[0].local_coordinates(pos)
        v = max(float(ego.speed), 3.0)
        for t in np.arange(0.25, self.CONFLICT_HORIZON + 1e-9, 0.25):
            s = long0 + v * t
            ln = lanes[0]
            if s > ln.length and len(lanes) > 1:
                s, ln = s - ln.length, lanes[1]
            pe = np.asarray(ln.position(s, 0.0))
            h = ln.heading_theta_at(s)
            fwd, lat = np.array([np.cos(h), np.sin(h)]), np.array([-np.sin(h), np.cos(h)])
            for po, vo in others:
                d = po + vo * t - pe
                if abs(float(d @ lat)) < self.CONFLICT_LATERAL and abs(float(d @ fwd)) < self.CONFLICT_LONGITUDINAL:
                    return float(v * t)
        return None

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
            vel = np.asarray(o.velocity)
            for ln in lanes:
                e_long, _ = ln.local_coordinates(pos)
                o_long, o_lat = ln.local_coordinates(p)
                d = o_long - e_long
                h = ln.heading_theta_at(o_long)
                v_lat = float(vel[0] * -np.sin(h) + vel[1] * np.cos(h))
                lat_soon = o_lat + v_lat * self.CUT_IN_LOOKAHEAD  # where it will be if it keeps drifting
                drifting_in = abs(o_lat) < 3.2 and abs(lat_soon) < abs(o_lat) - 0.3  # off its lane centre, moving in
                inside = abs(o_lat) < self.CUT_IN_LATERAL or (drifting_in and abs(lat_soon) < self.CUT_IN_LATERAL)
                if -self.CUT_IN_ALONGSIDE < d < self.MAX_LONG_DIST and inside:
                    d = max(d, 0.5 * (ego.LENGTH + getattr(o, "LENGTH", 4.5)) + 0.1)
                    if best_d is None or d < best_d:
                        best, best_d = o, d
        return best, best_d

    def _lane_speed(self, front_obj, front_dist) -> float:
        """Speed (km/h) a lane offers: its front car's speed plus GAP_GAIN km/h per metre of free gap."""
        if front_obj is None or front_dist is None or front_dist >= self.OVERTAKE_DIST:
            return float(self.MAX_SPEED)
        return float(min(self.MAX_SPEED, front_obj.speed_km_h + self.GAP_GAIN * max(0.0, front_dist - 10.0)))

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
        moved = self._toward_preferred_lane(so, current_lanes, front_speed)
        if moved is not None:
            return moved
        self.overtake_timer += 1
        return front, so.front_min_distance(), self.routing_target_lane

    def _toward_preferred_lane(self, so, current_lanes, front_speed):
        """One lane towards PREFERRED_LANE when its gaps are safe and it is not slower than this lane.

        The lane choice is a style of its own: the same view asks a keep-right and a keep-left
        driver for opposite steering, which the intention encoders can tell apart.
        """
        if self.PREFERRED_LANE is None or self.overtake_timer <= self.LANE_CHANGE_FREQ:
            return None
        if getattr(self.routing_target_lane, "radius", None):  # not in curves: a roundabout's keep-right left the road
            return None
        side, step = (0, -1) if self.PREFERRED_LANE == "left" else (-1, 1)
        idx = current_lanes.index(self.routing_target_lane)
        exists = so.left_lane_exist() if side == 0 else so.right_lane_exist()
        if not exists or not 0 <= idx + step < len(current_lanes):
            return None
        f_dist, b_dist = so.front_dist[side], so.back_dist[side]
        if f_dist < self.SAFE_LANE_CHANGE_DISTANCE or b_dist < self.SAFE_BACK_DISTANCE:
            return None
        f_obj = so.front_objs[side]
        if self._lane_speed(f_obj, f_dist) < min(front_speed, self.NORMAL_SPEED) - self.LANE_CHANGE_SPEED_INCREASE:
            return None
        lane = current_lanes[idx + step]
        nxt = self.control_object.navigation.next_ref_lanes
        if nxt and not any(lane.is_previous_lane_of(ln) for ln in nxt):
            return None  # a lane that does not go on along the route
        if idx + step in (0, len(current_lanes) - 1) and self._curve_ahead(self.CURVE_LOOKAHEAD):
            return None  # the edge lane into a curve: a keep-right driver touched the roundabout's continuous edge line
        return f_obj, f_dist, lane

    def _curve_ahead(self, distance: float) -> bool:
        """Whether the route has a curved lane within `distance` metres ahead of the ego."""
        nav = self.control_object.navigation
        graph = nav.map.road_network.graph
        lane = self.routing_target_lane
        ahead = lane.length - lane.local_coordinates(self.control_object.position)[0]
        start = nav._target_checkpoints_index[-1]  # the road after the current one
        for a, b in zip(nav.checkpoints[start:-1], nav.checkpoints[start + 1 :]):
            if ahead > distance:
                return False
            lanes = graph[a][b]
            if any(getattr(ln, "radius", None) for ln in lanes):
                return True
            ahead += lanes[0].length
        return False


class DeterministicExpertPolicy(BasePolicy):
    """MetaDrive's PPO expert (lidar-state MLP, shipped weights), mean action."""

    def act(self, agent_id=None):
        from metadrive.examples import expert

        action = expert(self.control_object, deterministic=True)
        self.action_info["action"] = action
        return action
