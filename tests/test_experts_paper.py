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
