"""The scenario records and the paper protocol's facts (REFERENCE.md §2b), on constructed and real cases."""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest

from emts.config import load_config
from emts.envs.config import EnvConfig, decision_limit_steps
from emts.envs.protocols import (PaperRewardSpec, ScenarioSpec, TrafficSpec, register_scenario, registered,
                                 scenario_spec)
from emts.envs.reward import Outcome, PaperStepState, paper_step_terms
from emts.envs.traffic import lane_target_speed_kmh
from emts.errors import UserError

NONE = Outcome(False, False, False, False)


# -- the records -------------------------------------------------------------------------------------
def test_six_records_with_the_papers_facts():
    keys = {(s.scenario, s.protocol) for s in registered()}
    assert {(sc, p) for sc in ("highway", "roundabout", "intersection") for p in ("strict", "paper")} <= keys
    hw, rb, ix = (scenario_spec(s, "paper") for s in ("highway", "roundabout", "intersection"))
    assert (hw.block_sequence, rb.block_sequence, ix.block_sequence) == ("SSSSSSSSSS", "OSOS", "SXSX")
    assert (hw.density, rb.density, ix.density) == (0.3, 0.3, 0.45)
    assert (hw.avg_speed_mps, rb.avg_speed_mps, ix.avg_speed_mps) == (5.0, 6.5, 4.0)
    assert hw.lanes == (4, 6) and hw.lane_width_m == (3.0, 4.0) and hw.start_lane == 2
    assert hw.traffic.mode == rb.traffic.mode == "released" and ix.traffic.mode == "trigger"
    assert hw.traffic.speed_kmh == 18.0 and hw.traffic.speed_spread_kmh == 2.0
    assert ix.uturn_share == pytest.approx(4 / 12) and ix.uturn_extra_m == 35.0
    strict = scenario_spec("highway", "strict")
    assert strict.lanes == (3, 3) and strict.train_maps is None and strict.reward == "emts"


def test_register_scenario_is_open_and_refuses_duplicates():
    spec = ScenarioSpec(scenario="highway-test-only", protocol="strict", block_sequence="S", lanes=(2, 2),
                        lane_width_m=(3.5, 3.5), traffic=TrafficSpec("trigger", 0.0), time_limit="min_mean_speed",
                        min_mean_speed_kmh=10.0)
    register_scenario(spec)
    try:
        assert scenario_spec("highway-test-only", "strict") is spec
        with pytest.raises(ValueError):
            register_scenario(spec)
        register_scenario(spec, replace=True)
    finally:
        from emts.envs import protocols

        protocols._REGISTRY.pop(("highway-test-only", "strict"))


@pytest.mark.parametrize("override, key", [
    ("protocol=fancy", "'protocol'"),
    ("maps=everything", "'maps'"),
    ("lanes=7", "'lanes'"),
    ("lanes=0", "'lanes'"),
])
def test_bad_protocol_values_are_one_line_errors(override, key):
    with pytest.raises(UserError, match=key) as exc:
        load_config(EnvConfig, None, [override])
    assert "\n" not in str(exc.value)


def test_strict_has_no_paper_map_set():
    with pytest.raises(UserError, match="env.maps"):
        load_config(EnvConfig, None, ["maps=paper"])
    assert load_config(EnvConfig, None, ["protocol=paper", "maps=heldout"]).map_set == "heldout"


# -- time limit --------------------------------------------------------------------------------------
def test_decision_time_limit_hand_computed():
    # 637.7 m at 5.0 m/s: int(127.5) + 1 = 128 decisions of 10 steps
    assert decision_limit_steps(637.7, 5.0) == 1280
    assert decision_limit_steps(300.0, 6.5) == (46 + 1) * 10
    assert decision_limit_steps(40.0, 4.0) == 110  # exactly 10 decisions -> 11
    cfg = EnvConfig(scenario="roundabout", protocol="paper")
    assert cfg.max_steps(300.0) == 470
    assert EnvConfig(protocol="paper", time_limit=77).max_steps(300.0) == 77
    # strict is unchanged: 250 m at 25 km/h = 36 s
    assert EnvConfig().max_steps(250.0) == 360
    assert cfg.max_steps_at(300.0, 6.5 * 3.6) == 470


# -- map sets ----------------------------------------------------------------------------------------
def test_paper_and_heldout_maps_never_overlap():
    for sc in ("highway", "roundabout", "intersection"):
        spec = scenario_spec(sc, "paper")
        assert list(spec.train_maps.seeds) == list(range(10))
        assert not set(spec.train_maps.seeds) & set(spec.heldout_maps.seeds)
        train = EnvConfig(scenario=sc, protocol="paper")
        held = EnvConfig(scenario=sc, protocol="paper", maps="heldout")
        assert {train.map_seed(s) for s in range(500)} == set(range(10))  # training seeds: the ten maps
        evals = [train.eval_seed_start + i for i in range(300)]
        assert {train.map_seed(s) for s in evals} == set(range(10))
        assert {held.map_seed(s) for s in evals} == set(spec.heldout_maps.seeds)
        assert {held.map_seed(s) for s in range(500)} == set(range(10))  # training never sees held-out maps


def test_uturn_share_and_strict_cycle():
    from emts.envs.scenarios import DrivingEnv

    paper = DrivingEnv("intersection", protocol="paper")  # no engine is started until reset
    n = 3000
    counts = Counter(paper._draw_task(s) for s in range(n))
    sd = math.sqrt(n * (4 / 12) * (8 / 12))
    assert abs(counts["uturn"] - n * 4 / 12) < 4 * sd
    assert set(counts) == {"straight", "left", "right", "uturn"}
    assert [paper._draw_task(s) for s in range(20)] == [paper._draw_task(s) for s in range(20)]
    strict = DrivingEnv("intersection")
    assert [strict._draw_task(s) for s in range(4)] == ["straight", "left", "right", "uturn"]


# -- reward ------------------------------------------------------------------------------------------
SPEC = PaperRewardSpec(broken_line=-0.4)


def _state(**kw):
    base = dict(progress_m=0.0, lateral_offset_m=0.0, lane_width_m=3.5, heading_error_rad=0.0, jerk=0.0,
                speed_mps=5.0, on_broken_line=False, decisions_left=10)
    return PaperStepState(**{**base, **kw})


def test_paper_reward_terms_on_constructed_cases():
    t = paper_step_terms(SPEC, 5.0, 10, _state(progress_m=1.0), NONE, 0.0)
    assert t.driving == pytest.approx(0.2) and t.heading == 0 and t.jerk == 0 and t.speed == 0 and t.termination == 0
    # lateral factor: 1 - 0.5 * 1.75 / 3.5 = 0.75; clipped at 0 far off the lane
    assert paper_step_terms(SPEC, 5.0, 10, _state(progress_m=1.0, lateral_offset_m=-1.75), NONE, 0).driving == pytest.approx(0.15)
    assert paper_step_terms(SPEC, 5.0, 10, _state(progress_m=1.0, lateral_offset_m=9.0), NONE, 0).driving == 0.0
    # per-decision amounts paid a tenth per step
    assert paper_step_terms(SPEC, 5.0, 10, _state(heading_error_rad=-0.5), NONE, 0).heading == pytest.approx(-0.15 * 0.5 / 10)
    assert paper_step_terms(SPEC, 5.0, 10, _state(jerk=15.0), NONE, 0).jerk == 0.0
    assert paper_step_terms(SPEC, 5.0, 10, _state(jerk=60.0), NONE, 0).jerk == pytest.approx(-0.6 * math.tanh(1.0) / 10)
    assert paper_step_terms(SPEC, 5.0, 10, _state(speed_mps=2.9), NONE, 0).speed == pytest.approx(-0.004)
    assert paper_step_terms(SPEC, 5.0, 10, _state(speed_mps=3.1), NONE, 0).speed == 0.0
    rb = PaperRewardSpec(speed_bonus_per_mps=0.005)
    assert paper_step_terms(rb, 6.5, 10, _state(speed_mps=10.0), NONE, 0).speed == pytest.approx(0.05 * 10 / 10 / 10)
    assert paper_step_terms(SPEC, 5.0, 10, _state(on_broken_line=True), NONE, 0).broken_line == -0.4


@pytest.mark.parametrize("outcome, value", [
    (Outcome(True, False, False, False), 10.0 + 0.4 * 7),
    (Outcome(False, True, False, False), -4.0),
    (Outcome(False, False, True, False), -5.0),
    (Outcome(False, False, False, True), -5.0),
])
def test_terminal_value_replaces_the_decisions_reward(outcome, value):
    """Six dense steps, then the episode ends inside the decision: the decision sums to the terminal value."""
    so_far = 0.0
    for k in range(6):
        t = paper_step_terms(SPEC, 5.0, 10, _state(progress_m=0.8, jerk=40.0, heading_error_rad=0.1), NONE, so_far)
        so_far += sum(t)
    last = paper_step_terms(SPEC, 5.0, 10, _state(progress_m=0.8, decisions_left=7), outcome, so_far)
    assert so_far + sum(last) == pytest.approx(value, abs=1e-12)


def test_traffic_lane_speeds():
    assert lane_target_speed_kmh(0, 4, 18.0, 2.0) == 20.0
    assert lane_target_speed_kmh(3, 4, 18.0, 2.0) == 16.0
    assert lane_target_speed_kmh(2, 5, 18.0, 2.0) == 18.0
    assert lane_target_speed_kmh(0, 1, 18.0, 2.0) == 18.0


def test_lane_count_and_width_in_range_over_many_map_seeds():
    """The map manager's draw, on the RNG MetaDrive seeds it with (the map seed)."""
    from emts.envs.offline import prepare_metadrive

    prepare_metadrive()
    from emts.envs.traffic import manager_classes

    _, map_manager_cls, _ = manager_classes()
    draw = map_manager_cls.add_random_to_map

    class Stub:
        lanes, lane_width_m = (4, 6), (3.0, 4.0)

    lanes, widths = [], []
    for seed in range(300):
        stub = Stub()
        stub.np_random = np.random.RandomState(seed)
        c = draw(stub, {})
        lanes.append(c["lane_num"])
        widths.append(c["lane_width"])
        again = Stub()
        again.np_random = np.random.RandomState(seed)
        assert draw(again, {}) == c  # same map seed, same lanes
    assert set(lanes) == {4, 5, 6}
    assert 3.0 <= min(widths) and max(widths) <= 4.0 and max(widths) - min(widths) > 0.8


# -- real MetaDrive ----------------------------------------------------------------------------------
def test_paper_highway_real_map_traffic_and_time_limit():
    """One real paper highway: lanes, start lane, route length by hand, the time limit, and traffic
    released near the start at 18 +- 2 km/h."""
    from emts.envs.scenarios import make_env

    env = make_env("highway", config=EnvConfig(protocol="paper"))
    try:
        _, info = env.reset(seed=3)
        assert info["map_seed"] == 3 and 4 <= info["lanes"] <= 6 and info["protocol"] == "paper"
        assert env.vehicle.lane_index[2] == 2
        # straight roads: each middle lane's length is the distance between its ends
        nav, net = env.vehicle.navigation, env.metadrive.engine.current_map.road_network
        by_hand = 0.0
        for a, b in zip(nav.checkpoints[:-1], nav.checkpoints[1:]):
            lanes = net.graph[a][b]
            mid = lanes[len(lanes) // 2]
            by_hand += float(np.linalg.norm(np.asarray(mid.position(mid.length, 0)) - np.asarray(mid.position(0, 0))))
        assert info["route_length_m"] == pytest.approx(by_hand, rel=1e-6)
        assert info["time_limit"] == (int(by_hand / 5.0) + 1) * 10
        traffic = env.metadrive.engine.traffic_manager
        cars = traffic.traffic_vehicles
        assert cars and traffic.block_triggered_vehicles == []  # all released at reset
        start = np.asarray(env.vehicle.position)
        dists = [float(np.linalg.norm(np.asarray(v.position) - start)) for v in cars]
        assert max(dists) < 300.0 + 120.0 and max(dists) < 0.8 * by_hand  # the far blocks are free
        targets = {env.metadrive.engine.get_policy(v.name).NORMAL_SPEED for v in cars}
        assert min(targets) >= 16.0 - 1e-9 and max(targets) <= 20.0 + 1e-9
        for _ in range(60):  # stand still: the released cars (all ahead) settle at their targets
            _, r, term, trunc, info = env.step(np.array([-1.0, 0.0]))
            assert not (term or trunc)
        speeds = [v.speed_km_h for v in traffic.traffic_vehicles]
        assert max(speeds) < 21.0 and np.median(speeds) > 8.0
        # full throttle into the pack: the decision the episode ends in sums to the terminal value
        decision = []
        for step in range(61, 1000):
            _, r, term, trunc, info = env.step(np.array([1.0, 0.0]))
            decision = [r] if step % 10 == 1 else decision + [r]
            if term or trunc:
                break
        assert term or trunc
        from emts.envs.reward import paper_terminal_value

        outcome = Outcome(info["success"], info["crash"], info["out_of_road"], info["timeout"])
        left = (env.max_steps - info["steps"]) // 10
        assert sum(decision) == pytest.approx(paper_terminal_value(env.cfg.spec.paper_reward, outcome, left), abs=1e-9)
    finally:
        env.close()


def test_paper_intersection_tasks_turn_at_the_last_junction():
    """SXSX: the task's exit is on the last block; a U-turn goes back out of it and gets the
    authors' 35 m; the time limit is the decision rule on that length."""
    from emts.envs.scenarios import make_env, route_length_middle_lane

    env = make_env("intersection", config=EnvConfig(scenario="intersection", protocol="paper"))
    try:
        seen = set()
        for seed in (0, 10, 30):  # all on map 0; their tasks: uturn, straight, left
            _, info = env.reset(seed=seed)
            seen.add(info["task"])
            nav = env.vehicle.navigation
            net = env.metadrive.engine.current_map.road_network
            last = env.metadrive.engine.current_map.blocks[-1]
            assert last.ID == "X"
            if info["task"] == "uturn":
                assert nav.checkpoints[-1] == last.pre_block_socket.negative_road.end_node
            else:
                assert nav.checkpoints[-1] in {s.positive_road.end_node for s in last.get_socket_list()}
            extra = 35.0 if info["task"] == "uturn" else 0.0
            route = route_length_middle_lane(nav, net) + extra
            assert info["route_length_m"] == pytest.approx(route)
            assert info["time_limit"] == (int(route / 4.0) + 1) * 10
        assert seen == {"uturn", "straight", "left"}
    finally:
        env.close()


class _StubCar:
    def __init__(self, name: str):
        self.id = name
        self.crash_vehicle = False
        self.speed_km_h = 20.0


def test_stuck_traffic_clearing_counts_consecutive_standing_steps_of_collided_cars_only():
    """A car goes once it has collided (at any earlier step) and then stood below 2 km/h for
    the set number of consecutive steps; moving again resets its count; a car that stands but
    never collided (a queue) stays."""
    from emts.envs.offline import prepare_metadrive
    from emts.envs.traffic import STUCK_KMH, manager_classes

    prepare_metadrive(render_3d=False)
    _, _, manager_cls = manager_classes()
    m = object.__new__(manager_cls)  # the bookkeeping only: no engine
    crashed, queued = _StubCar("crashed"), _StubCar("queued")
    m._traffic_vehicles, m._collided, m._standing_steps, m.cleared = [crashed, queued], set(), {}, 0
    m.clear_stuck_after_steps = 3
    removed = []
    m.clear_objects = lambda ids: removed.extend(ids)

    crashed.crash_vehicle = True  # touches another car while moving
    m._clear_stuck()
    crashed.crash_vehicle = False
    crashed.speed_km_h = queued.speed_km_h = STUCK_KMH / 2
    m._clear_stuck()
    m._clear_stuck()  # 2 standing steps
    crashed.speed_km_h = 5.0  # it moves: the count starts again
    m._clear_stuck()
    crashed.speed_km_h = 0.0
    m._clear_stuck()
    m._clear_stuck()
    assert removed == [] and m.cleared == 0
    m._clear_stuck()  # 3 consecutive standing steps after its collision
    assert removed == ["crashed"] and m.cleared == 1
    assert m._traffic_vehicles == [queued]  # standing 6 steps, never collided
    m._clear_stuck()
    assert removed == ["crashed"]


def test_stuck_traffic_clearing_needs_emts_traffic_manager():
    with pytest.raises(UserError, match="clear_stuck_traffic_s") as exc:
        load_config(EnvConfig, None, ["scenario=intersection", "clear_stuck_traffic_s=3"])
    assert "\n" not in str(exc.value)
    cfg = load_config(EnvConfig, None, ["scenario=intersection", "protocol=paper", "clear_stuck_traffic_s=3"])
    assert cfg.clear_stuck_traffic_s == 3.0


@pytest.mark.slow
def test_paper_intersection_jam_is_cleared_only_when_asked():
    """Real MetaDrive, seed 100000 with expert-normal: its traffic collides in the junction and
    stands; with clear_stuck_traffic_s the cars go (the first after 3 s of standing), without it none."""
    from emts.envs.scenarios import make_env
    from emts.envs.traffic import STUCK_KMH
    from emts.experts.drivers import make_driver

    stood_after_collision = {}
    for clear in (None, 3.0):
        env = make_env("intersection", config=EnvConfig(scenario="intersection", protocol="paper",
                                                        clear_stuck_traffic_s=clear))
        driver = make_driver("expert-normal")
        try:
            obs, _ = env.reset(seed=100000)
            driver.reset(env, 100000)
            collided, standing = set(), {}
            for _ in range(300):
                obs, _, terminated, truncated, _ = env.step(driver.act(obs, env))
                assert not (terminated or truncated)
                for v in env.metadrive.engine.traffic_manager._traffic_vehicles:
                    if v.crash_vehicle:
                        collided.add(v.id)
                    standing[v.id] = standing.get(v.id, 0) + 1 if (v.id in collided and v.speed_km_h < STUCK_KMH) else 0
            stood_after_collision[clear] = max(standing.values())
            cleared = env.traffic_cleared
        finally:
            env.close()
        if clear is None:
            assert cleared == 0
        else:
            assert cleared >= 1
    assert stood_after_collision[None] > 30  # without clearing a collided car stands longer than 3 s
    assert stood_after_collision[3.0] <= 30  # with it, none of those left stands longer
