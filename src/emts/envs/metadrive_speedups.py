"""Faster MetaDrive traffic, step for step the same simulation.

On the paper protocol's dense maps (about 40 IDM vehicles) MetaDrive 0.4.3 spends most of a step
in pure-Python bookkeeping for the traffic: the IDM's search for the vehicles ahead and behind,
the lidar's broad-phase search for the objects around each vehicle and the look-up of the
objects it hit (also in the lane localisation and the collision callback), and each traffic
vehicle's ``after_step``, which also computes the navigation vector and the step statistics that
only an agent's observation and ``info`` read; and ``wrap_to_pi`` on numpy scalars, which the
circular lanes' local coordinates call five times per vehicle and lane. :func:`install` replaces
those functions with versions that compute the same values (the same arithmetic and the same
contact tests in the same order, fewer repeated look-ups) and skip the statistics nobody reads
for traffic. ``tests/test_envs_speedups.py`` checks that every vehicle's position, heading and
speed stay bit-identical over a few hundred steps of the paper highway and the intersection,
with and without them.

Installed by :class:`emts.envs.scenarios.DrivingEnv` before it builds MetaDrive (every process
that drives: self-play and evaluation workers, the experts, the tests); :func:`uninstall` puts the
stock functions back.
"""

from __future__ import annotations

import math

import numpy as np

_STOCK: dict = {}
_F64 = np.float64


def _is_agent(vehicle) -> bool:
    for agent in vehicle.engine.agents.values():
        if agent is vehicle:
            return True
    return False


def _front_back_objs(cls, objs, lane, position, max_distance, ref_lanes=None):
    """``FrontBackObjects.get_find_front_back_objs`` with each object's lane and position read once."""
    if ref_lanes is not None:
        assert lane in ref_lanes
    idx = lane.index[-1] if ref_lanes is not None else None
    left_lane = ref_lanes[idx - 1] if ref_lanes is not None and idx > 0 else None
    right_lane = ref_lanes[idx + 1] if ref_lanes is not None and idx + 1 < len(ref_lanes) else None
    lanes = [left_lane, lane, right_lane]

    min_front_long = [max_distance if ln is not None else None for ln in lanes]
    min_back_long = [max_distance if ln is not None else None for ln in lanes]
    front_ret = [None, None, None]
    back_ret = [None, None, None]
    find_front_in_current_lane = [False, False, False]
    find_back_in_current_lane = [False, False, False]
    current_long = [ln.local_coordinates(position)[0] if ln is not None else None for ln in lanes]
    left_long = [ln.length - current_long[i] if ln is not None else None for i, ln in enumerate(lanes)]

    # the stock loop reads obj.lane for every (lane, obj) and obj.position where it needs it;
    # both are pure reads within a call, so read them once (objs is a set: iterate it once, in its order)
    objs = list(objs)
    obj_lanes = [obj.lane for obj in objs] if any(ln is not None for ln in lanes) else []
    positions: list = [None] * len(objs)
    for i, ln in enumerate(lanes):
        if ln is None:
            continue
        for j, obj in enumerate(objs):
            obj_lane = obj_lanes[j]
            if obj_lane is ln:
                if positions[j] is None:
                    positions[j] = obj.position
                long = ln.local_coordinates(positions[j])[0] - current_long[i]
                if min_front_long[i] > long > 0:
                    min_front_long[i] = long
                    front_ret[i] = obj
                    find_front_in_current_lane[i] = True
                if long < 0 and abs(long) < min_back_long[i]:
                    min_back_long[i] = abs(long)
                    back_ret[i] = obj
                    find_back_in_current_lane[i] = True
            elif not find_front_in_current_lane[i] and ln.is_previous_lane_of(obj_lane):
                if positions[j] is None:
                    positions[j] = obj.position
                long = obj_lane.local_coordinates(positions[j])[0] + left_long[i]
                if min_front_long[i] > long > 0:
                    min_front_long[i] = long
                    front_ret[i] = obj
            elif not find_back_in_current_lane[i] and obj_lane.is_previous_lane_of(ln):
                if positions[j] is None:
                    positions[j] = obj.position
                long = obj_lane.length - obj_lane.local_coordinates(positions[j])[0] + current_long[i]
                if min_back_long[i] > long:
                    min_back_long[i] = long
                    back_ret[i] = obj
    return cls(front_ret, back_ret, min_front_long, min_back_long)


def _is_previous_lane_of(self, target_lane, error_region=1e-1):
    """``AbstractLane.is_previous_lane_of``: the same sum, on Python floats instead of numpy scalars."""
    end, start = self.end, target_lane.start
    dx = float(end[0]) - float(start[0])
    dy = float(end[1]) - float(start[1])
    return math.sqrt(dx * dx + dy * dy) < error_region  # x**2 of a float64 is x*x, correctly rounded


def _object_from_node(node):
    """``metadrive.utils.utils.get_object_from_node`` with one tag look-up and no dict per call."""
    from metadrive.engine.engine_utils import get_engine
    from metadrive.type import MetaDriveType

    tag = node.getPythonTag(node.getName())
    if tag is None:
        return None
    name = tag.base_object_name
    if MetaDriveType.is_lane(tag.type_name):
        return get_engine().current_map.road_network.get_lane(name)
    return get_engine()._spawned_objects[name]  # what get_objects([name])[name] reads


def _surrounding_objects(self, vehicle, radius=50):
    """``Lidar.get_surrounding_objects``: the same contact test and the same set, built in the same
    order, with the detector, the engine and the object table looked up once per call; lanes are
    skipped by their tag instead of being looked up and then dropped."""
    from metadrive.type import MetaDriveType
    from metadrive.utils.coordinates_shift import panda_vector

    detector = self.broad_detectors.get(int(radius))
    if detector is None:
        detector = self.get_broad_phase_detector(radius)
    detector.setPos(panda_vector(vehicle.position))
    node = detector.node()
    engine = vehicle.engine
    contacts = engine.physics_world.dynamic_world.contactTest(node, True).getContacts()
    spawned = engine._spawned_objects
    is_lane = MetaDriveType.is_lane
    objs = set()
    for contact in contacts:
        other = contact.getNode0()
        if other == node:  # the stock code drops the detector from the pair with list.remove
            other = contact.getNode1()
        tag = other.getPythonTag(other.getName())
        if tag is None or is_lane(tag.type_name):
            continue
        objs.add(spawned[tag.base_object_name])
    objs.discard(vehicle)
    return objs


def _traffic_after_step(self):
    """``BaseVehicle.after_step`` for an agent; for traffic only what the simulation reads back
    (its lane, contacts, distance to the road's edges, out-of-route flag): the energy, overtake and
    navigation-command statistics go into a step-info dict the traffic manager drops."""
    if _is_agent(self):
        return _STOCK["after_step"](self)
    if self.navigation and self.config["navigation_module"]:
        self.navigation.update_localization(self)
    self._state_check()
    self.update_dist_to_left_right()
    self.out_of_route = self._out_of_route()
    return {}


def _checkpoint_info(self, lanes_id, ref_lane, ego_vehicle):
    """The navigation vector is an agent's observation; traffic's is never read (zeros stay)."""
    if self._show_navi_info or _is_agent(ego_vehicle):
        return _STOCK["checkpoint_info"](self, lanes_id, ref_lane, ego_vehicle)
    return self._navi_info[:self.CHECK_POINT_INFO_DIM], 0.0, None


_TAU = 2.0 * math.pi  # the stock code's 2 * np.pi


def _wrap_to_pi(x):
    """``metadrive.utils.math.wrap_to_pi`` for a scalar in Python float arithmetic: numpy's float64
    remainder and Python's are the same fmod with the same sign fix, so the value is the same bit
    for bit, and a float64 comes back as a float64. About 5x faster on a float64, which the lanes'
    phases are (arrays go to the stock function)."""
    kind = type(x)
    if kind is float:
        a = x % _TAU
        return a - _TAU if a > math.pi else a
    if kind is _F64:
        a = float(x) % _TAU
        return _F64(a - _TAU if a > math.pi else a)
    return _STOCK["wrap_to_pi"](x)


def _targets():
    from metadrive.component.lane.abs_lane import AbstractLane
    from metadrive.component.navigation_module.node_network_navigation import NodeNetworkNavigation
    from metadrive.component.sensors import lidar
    from metadrive.component.vehicle import base_vehicle
    from metadrive.component.vehicle.base_vehicle import BaseVehicle
    from metadrive.engine.core import collision_callback
    from metadrive.policy.idm_policy import FrontBackObjects
    from metadrive.utils.pg import utils as pg_utils
    from metadrive.base_class import base_object
    from metadrive.component.lane import circular_lane, point_lane
    from metadrive.policy import idm_policy
    from metadrive.utils import coordinates_shift
    from metadrive.utils import math as md_math

    return {
        "wrap_to_pi": (md_math, "wrap_to_pi", _wrap_to_pi),
        # each module that imported it by name (the lanes' local coordinates, headings, the IDM)
        **{f"wrap_to_pi_{m.__name__.rsplit('.', 1)[-1]}": (m, "wrap_to_pi", _wrap_to_pi)
           for m in (circular_lane, point_lane, base_vehicle, base_object, idm_policy, coordinates_shift)},
        "front_back": (FrontBackObjects, "get_find_front_back_objs", classmethod(_front_back_objs)),
        "is_previous": (AbstractLane, "is_previous_lane_of", _is_previous_lane_of),
        # each module that imported metadrive.utils.utils.get_object_from_node by name
        "object_from_node": (lidar, "get_object_from_node", _object_from_node),
        "object_from_node_localization": (pg_utils, "get_object_from_node", _object_from_node),
        "object_from_node_collisions": (collision_callback, "get_object_from_node", _object_from_node),
        "object_from_node_vehicle": (base_vehicle, "get_object_from_node", _object_from_node),
        "surrounding_objects": (lidar.Lidar, "get_surrounding_objects", _surrounding_objects),
        "after_step": (BaseVehicle, "after_step", _traffic_after_step),
        "checkpoint_info": (NodeNetworkNavigation, "_get_info_for_checkpoint", _checkpoint_info),
    }


def install() -> None:
    """Replace the stock functions (idempotent)."""
    if _STOCK:
        return
    for key, (owner, name, fast) in _targets().items():
        _STOCK[key] = owner.__dict__[name]
        setattr(owner, name, fast)


def uninstall() -> None:
    """Put the stock functions back."""
    if not _STOCK:
        return
    for key, (owner, name, _) in _targets().items():
        setattr(owner, name, _STOCK[key])
    _STOCK.clear()


def installed() -> bool:
    return bool(_STOCK)
