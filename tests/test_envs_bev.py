"""The bird's-eye view is in the true ego frame at one scale (emts.envs.bev), checked against
the simulator's own coordinates in the roundabout, where the heading sweeps through 2 pi."""

import numpy as np
import pytest

from emts.envs.bev import PX_PER_M, ego_to_pixel, world_to_ego


def test_pixel_mapping_forward_up_left_left():
    r, c = ego_to_pixel(np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 3.5]]))
    np.testing.assert_allclose(r, [42, 42 - 14, 42])
    np.testing.assert_allclose(c, [42, 42, 42 - 4.9])  # left = lower column, 1.4 px/m
    assert PX_PER_M == pytest.approx(1.4)


@pytest.mark.parametrize("heading", [0.0, 0.7, np.pi / 2, -2.5])
def test_world_to_ego_puts_the_heading_direction_forward(heading):
    pos = np.array([3.0, -2.0])
    ahead = pos + 5.0 * np.array([np.cos(heading), np.sin(heading)])
    left = pos + 2.0 * np.array([-np.sin(heading), np.cos(heading)])
    np.testing.assert_allclose(world_to_ego(np.stack([ahead, left]), pos, heading), [[5.0, 0.0], [0.0, 2.0]], atol=1e-12)


def _lit(channel: np.ndarray, xy: np.ndarray, threshold: int) -> bool:
    r, c = ego_to_pixel(xy)
    r, c = int(round(float(r))), int(round(float(c)))
    if not (1 <= r < 83 and 1 <= c < 83):
        return False
    return bool(channel[r - 1:r + 2, c - 1:c + 2].max() > threshold)


def test_every_channel_is_in_the_ego_frame_in_curves():
    """Lane centre ahead (road channel), past positions (history channel) and other vehicles
    (traffic channel) appear where the ego-frame mapping puts them while the heading turns."""
    from emts.envs import make_env
    from emts.experts.drivers import make_driver

    env = make_env("roundabout", time_limit=170)
    try:
        obs, _ = env.reset(seed=100004)
        drv = make_driver("expert-normal")
        drv.reset(env, 100004)
        positions = []
        hits = {"road": [], "history": [], "traffic": []}
        headings = []
        for t in range(170):
            obs, _, term, trunc, _ = env.step(drv.act(obs, env))
            if term or trunc:
                break
            v = env.vehicle
            p, h = np.asarray(v.position, dtype=np.float64), float(v.heading_theta)
            positions.append(p)
            if abs(h) < 0.3:
                continue  # MetaDrive's own view is right near heading 0: test where it is not
            headings.append(h)
            long, _ = v.lane.local_coordinates(p)
            centre = np.asarray(v.lane.position(min(long + 12.0, v.lane.length), 0.0))
            hits["road"].append(_lit(obs[0], world_to_ego(centre, p, h), 90))
            if len(positions) > 11:
                past = world_to_ego(positions[-11], p, h)  # 10 steps ago (history is every 5 steps)
                if np.linalg.norm(past) > 3.0:
                    hits["history"].append(_lit(obs[1], past, 128))
            for other in env.metadrive.engine.traffic_manager.vehicles:
                if other is v:
                    continue
                xy = world_to_ego(np.asarray(other.position), p, h)
                if 4.0 < np.linalg.norm(xy) < 25.0:
                    hits["traffic"].append(_lit(obs[2], xy, 128))
        assert np.ptp(headings) > 0.6, "the route should turn"
        for key, min_checks in (("road", 10), ("history", 10), ("traffic", 5)):
            assert len(hits[key]) >= min_checks, key
            assert np.mean(hits[key]) >= 0.9, (key, np.mean(hits[key]), len(hits[key]))
    finally:
        env.close()
