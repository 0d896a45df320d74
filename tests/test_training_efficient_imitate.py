"""EfficientImitate on the shared search / learner: reward, search settings, a tiny toy run."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from emts.config import from_dict
from emts.training.config import TrainConfig
from emts.training.presets import merge, preset_for


def toy_config(algo: str = "efficient-imitate", **over) -> TrainConfig:
    return from_dict(TrainConfig, merge(merge(preset_for(algo, "toy"), {"algo": algo, "scenario": "toy",
                                                                        "log": {"progress": False}}), over))


def test_discriminator_reward_sign_and_range():
    from emts.training.efficient_imitate import imitation_reward

    d = torch.tensor([-20.0, -1.0, 0.0, 1.0, 3.0])
    r = imitation_reward(d)
    # -log(1 - sigmoid(D)), by hand
    expected = [-math.log(1.0 - 1.0 / (1.0 + math.exp(-x))) for x in d.tolist()]
    assert torch.allclose(r, torch.tensor(expected), atol=1e-6)
    assert abs(float(r[2]) - math.log(2.0)) < 1e-6 and abs(float(r[3]) - 1.3132617) < 1e-6
    assert bool((r >= 0).all()) and bool((r[1:] > r[:-1]).all()) and float(r[0]) < 1e-8
    assert np.allclose(imitation_reward(d.numpy().astype(np.float64)), expected)


def test_network_search_reward_is_the_imitation_reward():
    from emts.training import build

    cfg = toy_config()
    parts = build.build_parts(cfg)
    assert parts.network_config.reward_head == "discriminator" and parts.network_config.bc_head
    net = build.new_network(cfg, parts, 0)
    s = net.initial_inference(torch.zeros(3, 1, 8, 8, dtype=torch.uint8)).state
    a = torch.tensor([[0.5, 0.1], [-0.2, 0.3], [0.9, -0.9]])
    d = net.reward_logits(s, a)[:, 0]
    assert torch.allclose(net.recurrent_inference(s, a).reward, -torch.log1p(-torch.sigmoid(d)), atol=1e-5)


def test_config_reaches_the_shared_search_unchanged():
    from emts.search import SearchSettings
    from emts.training import build
    from emts.training.actor import search_settings

    base = toy_config("smz-continuous", search={"num_simulations": 7, "num_samples": 6, "pb_c_init": 1.5})
    ei = toy_config(search={"num_simulations": 7, "num_samples": 6, "pb_c_init": 1.5})
    s_ei = search_settings(ei, build.build_parts(ei).adapter)
    s_base = search_settings(base, build.build_parts(base).adapter)
    assert type(s_ei) is SearchSettings and s_ei == s_base
    assert (s_ei.num_simulations, s_ei.num_samples, s_ei.discount) == (7, 6, 0.99)


def test_children_come_from_policy_and_bc_heads_with_uniform_prior():
    from emts.training import build
    from emts.training.adapters import RootParams

    cfg = toy_config()
    parts = build.build_parts(cfg)
    net = build.new_network(cfg, parts, 0)
    ad = parts.adapter
    gen = torch.Generator().manual_seed(0)
    with torch.inference_mode():
        out = net.initial_inference(torch.zeros(2, 1, 8, 8, dtype=torch.uint8))
        kids = ad.root_children(net, out, None, 8, gen, np.random.default_rng(0), RootParams())
        assert kids.actions.shape == (2, 8, 2) and np.all(kids.prior_logits == 0) and np.all(np.abs(kids.actions) < 1)
        rec = net.recurrent_inference(out.state, torch.zeros(2, 2))
        acts, logits, valid = ad.expand(net, rec, 8, gen)
        assert acts.shape == (2, 8, 2) and np.all(logits == 0) and valid is None
        # expand reads the bc head from the whole output: a far-off bc head moves the last K_bc children only
        far = rec._replace(bc_policy=torch.cat([rec.bc_policy[:, :1], torch.full_like(rec.bc_policy[:, 1:], 0.0)], 1))
        far.bc_policy[:, 1:3] = 3.0  # component means at atanh^-1 -> tanh(3) ~ 0.995
        far.bc_policy[:, 3:] = -6.0  # tiny spreads
        a2, _, _ = ad.expand(net, far, 8, torch.Generator().manual_seed(0))
        assert np.all(a2[:, 4:] > 0.99) and not np.all(a2[:, :4] > 0.99)
    assert ad.split(8) == (4, 4)


def test_missing_demonstrations_is_a_user_error(tmp_path, monkeypatch):
    from emts.errors import UserError
    from emts.training.efficient_imitate import dataset_demos

    monkeypatch.chdir(tmp_path)
    with pytest.raises(UserError, match="emts experts collect"):
        dataset_demos((), "highway")
    with pytest.raises(UserError, match="emts experts collect"):
        dataset_demos((str(tmp_path / "nope"),), "highway")


def test_efficient_imitate_trains_on_the_toy_task_and_its_checkpoint_evaluates(tmp_path):
    from emts.evaluation.evaluate import run_episode
    from emts.training.agent import load_trained_agent
    from emts.training.toy import ToyLaneEnv
    from emts.training.trainer import train

    cfg = toy_config(env_steps=300, search={"num_simulations": 4, "num_samples": 4},
                     eval={"episodes": 2, "every_env_steps": 300, "workers": 2}, selfplay={"workers": 4},
                     learner={"min_replay_decisions": 32, "batch_size": 16, "replay_ratio": 8},
                     imitation={"toy_episodes": 3}, targets={"unroll_steps": 2, "td_steps": 3})
    res = train(cfg, tmp_path / "run")
    assert res.counters.env_steps >= 300 and res.counters.learner_steps > 0 and len(res.evals) >= 2
    import csv

    rows = list(csv.DictReader(open(tmp_path / "run" / "train.csv")))
    assert rows and all(np.isfinite(float(r["loss_total"])) for r in rows if r["loss_total"])
    agent = load_trained_agent(tmp_path / "run")
    r = run_episode(ToyLaneEnv(), agent, 5)
    assert r.decisions == r.steps and r.steps > 0  # per-step actions


def _fake_episode(seed: int, n: int) -> dict:
    dones = np.zeros(n, bool)
    dones[-1] = True
    return {"obs": np.full((n, 5, 84, 84), seed, np.uint8), "actions": np.tile(np.float32([1.0, -0.5]), (n, 1)),
            "rewards": np.zeros(n, np.float32), "speed_mps": np.zeros(n, np.float32), "dones": dones,
            "front_dist_m": np.full(n, np.inf, np.float32), "lane_index": np.zeros(n, np.int16),
            "road": np.asarray(["r"] * n), "seed": seed, "success": True, "crash": False, "out_of_road": False,
            "timeout": False, "route_completion": 1.0, "length": n, "episode_return": 1.0, "route_length_m": 1.0,
            "distance_m": 1.0, "time_limit": 100, "task": "lane", "expert": "x", "scenario": "highway"}


def test_collected_datasets_are_read_as_demonstrations(tmp_path, monkeypatch):
    import json

    from emts.experts.dataset import FORMAT, FORMAT_VERSION, MANIFEST, write_episode
    from emts.training.efficient_imitate import dataset_demos

    root = tmp_path / "x" / "highway"
    for seed, n in ((0, 3), (1, 2)):
        write_episode(root, _fake_episode(seed, n))
    (root / MANIFEST).write_text(json.dumps({"format": FORMAT, "format_version": FORMAT_VERSION, "expert": "x",
                                             "scenario": "highway", "episodes": [{"seed": 0}, {"seed": 1}]}))
    demos = dataset_demos((str(root),), "highway")
    assert demos.obs.shape == (5, 5, 84, 84) and demos.end.tolist() == [3, 3, 3, 5, 5]
    assert np.all(np.abs(demos.actions) < 1) and np.allclose(demos.actions[:, 1], -0.5)
    from emts.errors import UserError

    with pytest.raises(UserError, match="roundabout"):
        dataset_demos((str(root),), "roundabout")
    # a run under the paper protocol does not read demonstrations recorded under the strict one
    with pytest.raises(UserError, match="recorded under the strict protocol, this run trains under paper"):
        dataset_demos((str(root),), "highway", "paper")
    paper = tmp_path / "y" / "highway"
    write_episode(paper, _fake_episode(7, 4))
    (paper / MANIFEST).write_text(json.dumps({"format": FORMAT, "format_version": FORMAT_VERSION, "expert": "y",
                                              "scenario": "highway", "env_config": {"protocol": "paper"},
                                              "episodes": [{"seed": 7}]}))
    import emts.training.efficient_imitate as ei

    monkeypatch.setattr(ei, "demo_roots", lambda dirs, scenario: [root, paper])  # what runs/experts/data/ would hold
    assert dataset_demos((), "highway", "paper").end.tolist() == [4] * 4  # the strict set passed over
    assert dataset_demos((), "highway", "strict").end.tolist() == [3, 3, 3, 5, 5]
    monkeypatch.setattr(ei, "demo_roots", lambda dirs, scenario: [root])
    with pytest.raises(UserError, match="recorded under the paper protocol; .* --env.protocol paper"):
        dataset_demos((), "highway", "paper")


def test_expert_value_targets_use_the_imitation_reward():
    from emts.training import build
    from emts.training.efficient_imitate import Demos, Imitation

    cfg = toy_config(targets={"unroll_steps": 1, "td_steps": 2})
    parts = build.build_parts(cfg)
    net = build.new_network(cfg, parts, 0)
    torch.nn.init.normal_(net.pred_out.weight, std=0.3)  # non-trivial D and values
    rng = np.random.default_rng(0)
    obs = rng.integers(0, 255, (4, 1, 8, 8), dtype=np.uint8)
    acts = rng.uniform(-0.9, 0.9, (4, 2)).astype(np.float32)
    im = Imitation(cfg, net, parts.adapter, demos=Demos.from_episodes([(obs, acts)]))
    b = im._expert_batch(np.array([0, 3]), cfg.targets)
    with torch.no_grad():
        out = net.initial_inference(torch.from_numpy(obs))
        r = torch.nn.functional.softplus(net.reward_logits(out.state, torch.from_numpy(acts))[:, 0]).numpy()
        v = out.value.numpy()
    g = 0.99
    assert np.allclose(b.values[0], [r[0] + g * r[1] + g ** 2 * v[2], r[1] + g * r[2] + g ** 2 * v[3]], atol=1e-4)
    assert np.allclose(b.values[1], [r[3], 0.0], atol=1e-4) and b.value_mask.tolist() == [[1, 1], [1, 1]]
    assert b.policy_mask.sum() == 0 and b.reward_mask.sum() == 0
