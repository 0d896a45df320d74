"""Paper-protocol experts: protocol-picked styles, outcome-aware windows, shipped encoder sets."""

from types import SimpleNamespace

import numpy as np
import pytest

from emts.errors import UserError


def _episode(L=60, crash=False, out_of_road=False):
    return {"obs": np.zeros((L, 5, 84, 84), np.uint8), "actions": np.zeros((L, 2), np.float32),
            "speed_mps": np.zeros(L, np.float32), "length": L, "crash": crash, "out_of_road": out_of_road}


@pytest.mark.parametrize("crash,out_of_road,kept", [(False, False, 26), (True, False, 20), (False, True, 20)])
def test_failure_drop_steps_drops_only_the_windows_before_a_failure(crash, out_of_road, kept):
    from emts.experts.train import episode_windows

    ep = _episode(60, crash, out_of_road)
    starts = episode_windows(ep, 10, 2, failure_drop_steps=20)[3]
    assert len(starts) == kept  # 26 windows start at 0..50; a failed episode keeps those starting before step 40
    if crash or out_of_road:
        assert starts.max() == 38
    assert len(episode_windows(ep, 10, 2)[3]) == 26  # off by default


class _Policy:
    NORMAL_SPEED, PREFERRED_LANE = 10, None

    def __init__(self, vehicle, seed):
        pass


@pytest.mark.parametrize("protocol,speed,lane", [("paper", 30, "right"), ("strict", 40, None)])
def test_the_env_protocol_picks_the_style(protocol, speed, lane):
    from emts.experts.drivers import MetaDrivePolicyDriver

    d = MetaDrivePolicyDriver("expert-x", _Policy, {"paper": {"NORMAL_SPEED": 30, "PREFERRED_LANE": "right"}},
                              NORMAL_SPEED=40)
    d.reset(SimpleNamespace(cfg=SimpleNamespace(protocol=protocol), vehicle=None), 0)
    assert (d.policy.NORMAL_SPEED, d.policy.PREFERRED_LANE) == (speed, lane)
    assert _Policy.NORMAL_SPEED == 10  # the base class is untouched


def test_paper_styles_differ_in_lane_choice_speed_and_headway():
    from emts.experts.drivers import EXPERTS, PAPER_STYLE_CHANGES

    styles = [PAPER_STYLE_CHANGES[e] for e in EXPERTS]
    assert len({s["PREFERRED_LANE"] for s in styles}) == 3
    assert len({s["NORMAL_SPEED"] for s in styles}) == 3 and len({s["TIME_HEADWAY"] for s in styles}) == 3


def test_shipped_encoder_paths_by_protocol_and_scenario(tmp_path, monkeypatch):
    from emts.experts import encoder

    names = encoder.DEFAULT_EXPERTS
    for folder in (tmp_path / "paper", tmp_path / "paper" / "roundabout"):
        folder.mkdir(parents=True, exist_ok=True)
        for n in names:
            (folder / f"{n}.safetensors").write_bytes(b"x")
    monkeypatch.setattr(encoder, "SHIPPED_SETS", {"paper": tmp_path / "paper", "strict": tmp_path / "none"})
    assert encoder.shipped_encoder_paths("paper", "highway") == tuple(tmp_path / "paper" / f"{n}.safetensors"
                                                                       for n in names)
    assert encoder.shipped_encoder_paths("paper", "roundabout")[0].parent == tmp_path / "paper" / "roundabout"
    with pytest.raises(UserError, match="missing"):
        encoder.shipped_encoder_paths("strict", "highway")
    with pytest.raises(UserError, match="protocol 'bogus'"):
        encoder.shipped_encoder_paths("bogus", "highway")


@pytest.mark.parametrize("protocol", ["strict", "paper"])
def test_shipped_sets_exist_and_load(protocol):
    from emts.experts.encoder import DEFAULT_EXPERTS, ExpertEnsemble, shipped_encoder_paths

    ens = ExpertEnsemble.load([str(p) for p in shipped_encoder_paths(protocol, "highway")])
    assert ens.names == list(DEFAULT_EXPERTS)


@pytest.mark.parametrize("protocol", ["paper", "strict"])
def test_the_follower_keeps_its_lane_under_every_protocol(protocol):
    """The time-limit probe: the same lane keeper everywhere, with voluntary lane changes off."""
    from emts.experts.drivers import BUILTIN_DRIVERS, make_driver

    d = make_driver("follower")
    d.policy_cls = _Policy  # resolve the class attributes without a MetaDrive vehicle
    d.reset(SimpleNamespace(cfg=SimpleNamespace(protocol=protocol), vehicle=None), 0)
    assert "follower" in BUILTIN_DRIVERS
    assert d.policy.LANE_CHANGE_FREQ >= 10 ** 9 and d.policy.LANE_CHANGE_SPEED_INCREASE >= 1000
    assert d.policy.NORMAL_SPEED >= 40  # brisk: it is held back only by the car ahead


class _Lane:
    def __init__(self, length, radius=None):
        self.length, self.radius = length, radius

    def local_coordinates(self, position):
        return position, 0.0  # the ego's longitudinal position is its `position` here


def _styled_on_route(roads, ego_at):
    """A StyledIDMPolicy on a route of roads [(length, curved)], the ego `ego_at` metres into the first."""
    from emts.experts.policies import StyledIDMPolicy

    nodes = [f"n{i}" for i in range(len(roads) + 1)]
    lanes = [[_Lane(length, 20.0 if curved else None)] * 3 for length, curved in roads]
    graph = {a: {b: ls} for a, b, ls in zip(nodes[:-1], nodes[1:], lanes)}
    nav = SimpleNamespace(map=SimpleNamespace(road_network=SimpleNamespace(graph=graph)), checkpoints=nodes,
                          _target_checkpoints_index=[0, 1])
    policy = object.__new__(StyledIDMPolicy)
    policy.control_object = SimpleNamespace(navigation=nav, position=ego_at)
    policy.routing_target_lane = lanes[0][0]
    return policy


@pytest.mark.parametrize("roads,ego_at,distance,ahead", [
    ([(100, False), (50, False), (30, True)], 0, 120, False),   # the curve starts 150 m ahead
    ([(100, False), (50, False), (30, True)], 40, 120, True),   # ... and 110 m ahead
    ([(100, False), (50, False), (30, True)], 40, 100, False),  # ... beyond a 100 m look
    ([(100, False), (50, False), (30, False)], 90, 500, False),  # a straight route
    ([(100, False), (30, True)], 99, 1, True),                  # the curve is the next road
])
def test_curve_ahead_measures_along_the_route(roads, ego_at, distance, ahead):
    assert _styled_on_route(roads, ego_at)._curve_ahead(distance) is ahead


@pytest.mark.slow
def test_the_keep_right_driver_stays_on_the_paper_roundabout():
    """Paper roundabout, evaluation seed 100001: keep-right once moved onto the edge lane and touched its line."""
    from emts.envs.scenarios import make_env
    from emts.experiments.grid import load_grid
    from emts.experiments.references import reference_env
    from emts.experts.drivers import make_driver

    env_cfg, _ = reference_env(load_grid("configs/experiments/paper.yaml"), "roundabout")
    env = make_env("roundabout", config=env_cfg)
    try:
        driver = make_driver("expert-normal")
        obs, info = env.reset(seed=100001)
        driver.reset(env, 100001)
        for _ in range(300):  # past the roundabout's entry (left the road at step 144)
            obs, r, term, trunc, info = env.step(driver.act(obs, env))
            if term or trunc:
                break
        assert not info.get("out_of_road")
        assert info["route_completion"] > 0.3
    finally:
        env.close()
