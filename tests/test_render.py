"""emts render: the issue's command writes a GIF (and MP4) on MetaDrive's highway; frames carry the
chosen skill, the root's candidates by visit share and the experts' intentions; the geometry
puts decoded trajectories where the car goes; bad input gets one-line errors and no files."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.test_api import untrained_highway_checkpoint

from cli_helpers import run_cli, one_line_error


def test_render_expert_aggressive_writes_a_gif(tmp_path):
    """The issue's command, whole episode: one GIF frame per decision plus the final scene."""
    from PIL import Image

    from emts.evaluation.render import FIG_PX, mp4_available

    out = tmp_path / "video"
    r = run_cli("render", "--scenario", "highway", "--policy", "expert-aggressive", "--episodes", "1", "--out", str(out))
    assert r.returncode == 0, r.stderr[-3000:]
    summary = json.loads((out / "render.json").read_text())
    (ep,) = summary["episodes"]
    gif = out / "highway_expert-aggressive_seed100000.gif"
    assert str(gif) in ep["files"] and ep["outcome"] in ("success", "crash", "out of road", "timeout")
    with Image.open(gif) as im:
        assert im.size == (FIG_PX, FIG_PX) and im.n_frames == ep["decisions"] + 1 >= 3
        im.seek(im.n_frames // 2)
        rgb = np.asarray(im.convert("RGB"))
        assert len(np.unique(rgb.reshape(-1, 3), axis=0)) > 8  # a drawn scene, not a blank frame
    if mp4_available():
        mp4 = out / "highway_expert-aggressive_seed100000.mp4"
        assert mp4.read_bytes()[4:8] == b"ftyp" and mp4.stat().st_size > 1000
    assert (out / "run_info.json").is_file()


def test_search_agent_frames_show_candidates_and_experts(tmp_path):
    """A search agent's frames: every valid root child drawn with its visit share (shares sum to 1),
    the chosen trajectory starts at the ego, the three experts' intentions are drawn."""
    from emts.envs.scenarios import make_env
    from emts.evaluation.render import FrameDrawer, Policy, render_episode, road_geometry

    policy = Policy(str(untrained_highway_checkpoint(tmp_path / "ckpt", simulations=6)))
    env = make_env("highway", time_limit=40)
    try:
        frames, result = render_episode(env, policy, 100002, max_decisions=2)
        drawer = FrameDrawer(*road_geometry(env))
        image = drawer.draw(frames[0])
    finally:
        env.close()
    assert len(frames) == result["decisions"] + 1 and result["decisions"] >= 1
    f = frames[0]
    assert len(f.candidates) >= 10 and sum(s for _, s in f.candidates) == pytest.approx(1.0)
    assert [n for n, _ in f.experts] == ["expert-normal", "expert-aggressive", "expert-cruise"]
    assert f.chosen.shape == (11, 2)
    np.testing.assert_allclose(f.chosen[0], [f.scene.ego.x, f.scene.ego.y])
    # the car starts at this speed, so the chosen skill's path and the driven path both start at the ego
    np.testing.assert_allclose(f.driven[0], f.chosen[0])
    assert image.shape == (560, 560, 3) and image.dtype == np.uint8


def test_per_step_baseline_gets_one_frame_per_skill_length(tmp_path):
    """A MuZero-style run acts per step: a frame covers T = 10 of its steps, with the driven path
    and the shipped experts' intentions, no candidates (its children are actions, not skills)."""
    from emts.envs.scenarios import make_env
    from emts.evaluation.render import Policy, render_episode

    policy = Policy(str(untrained_highway_checkpoint(tmp_path / "mz", simulations=4, algo="muzero")))
    env = make_env("highway", time_limit=40)
    try:
        frames, result = render_episode(env, policy, 100003, horizon=10, max_decisions=2)
    finally:
        env.close()
    assert result["decisions"] == 2 and result["steps"] == 20 and len(frames) == 3
    for f in frames[:2]:
        assert f.chosen is None and f.candidates == () and len(f.driven) == 11
        assert [n for n, _ in f.experts] == ["expert-normal", "expert-aggressive", "expert-cruise"]


def test_geometry_puts_a_decoded_path_where_the_car_goes():
    """Full throttle, straight: the path runs along the ego's heading; a left steer bends it to the
    ego's left (MetaDrive's frame: heading theta, left = +90 degrees)."""
    from emts.evaluation.render import Car, Scene, predicted_paths, to_world

    ego = Car(10.0, -5.0, np.pi / 2, 4.5, 1.8)  # facing +y
    scene = Scene(ego, 5.0, ())
    straight = predicted_paths(np.tile([1.0, 0.0], (10, 1)), scene)
    assert straight.shape == (11, 2)
    np.testing.assert_allclose(straight[:, 0], 10.0, atol=1e-9)
    assert np.all(np.diff(straight[:, 1]) > 0) and 4.0 < straight[-1, 1] + 5.0 < 9.0
    left = predicted_paths(np.tile([0.5, 1.0], (10, 1)), scene)
    assert left[-1, 0] < 10.0 - 0.3  # facing +y, the left is -x
    np.testing.assert_allclose(to_world(np.array([[[1.0, 2.0, 0.0, 0.0]]]), ego)[0, 0], [8.0, -4.0])


def test_drawn_chosen_path_is_black_where_it_should_be():
    from emts.evaluation.render import Car, Frame, FrameDrawer, Scene

    square = np.array([[-50.0, -4.0], [50.0, -4.0], [50.0, 4.0], [-50.0, 4.0]])
    drawer = FrameDrawer([square], [])
    ego = Car(0.0, 0.0, 0.0, 4.5, 1.8)
    path = np.stack([np.linspace(0, 12, 13), np.zeros(13)], -1)
    without = drawer.draw(Frame(Scene(ego, 5.0, ()), "test", None, None, (), ()))
    with_path = drawer.draw(Frame(Scene(ego, 5.0, ()), "test", path, None, (), ()))
    px = drawer.ax.transData.transform([[10.0, 0.0]])[0]  # display coordinates, origin bottom-left
    col, row = int(round(px[0])), int(round(with_path.shape[0] - px[1]))
    assert with_path[row, col].max() < 60 and without[row, col].min() > 60  # black line over grey road


def test_bad_input_is_one_line_and_writes_nothing(tmp_path, capsys):
    from emts.cli import main

    def error(*args) -> str:
        assert main(["render", *args]) != 0
        return one_line_error(capsys.readouterr().err)

    out = tmp_path / "none"
    assert "unknown policy" in error("--scenario", "highway", "--policy", "no-such-policy", "--out", str(out))
    blocker = tmp_path / "file.txt"
    blocker.write_text("x")
    assert "cannot write" in error("--scenario", "highway", "--policy", "expert-aggressive", "--out", str(blocker / "sub"))
    assert "scenario" in error("--scenario", "moon", "--policy", "expert-aggressive", "--out", str(out))
    assert "not found" in error("--scenario", "highway", "--policy", "encoder:/no/such.safetensors", "--out", str(out))
    assert "--episodes" in error("--scenario", "highway", "--policy", "expert-aggressive", "--episodes", "0",
                                 "--out", str(out))
    assert not out.exists()
