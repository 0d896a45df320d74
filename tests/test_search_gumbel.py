"""The Gumbel root (emts.search.gumbel): the sequential-halving schedule, the completed Q and its
transform, the final choice and the improved policy, checked by hand on bandits."""

from __future__ import annotations

import numpy as np
import pytest

from emts.search import SearchSettings, search, select_action
from emts.search.gumbel import MAXVISIT_INIT, VALUE_SCALE, completed_q, considered_visits
from test_search import bandit


def gumbel_settings(k: int, sims: int, **kw) -> SearchSettings:
    kw.setdefault("gumbel_scale", 0.0)
    return SearchSettings(num_simulations=sims, num_samples=k, root_exploration_fraction=0.0,
                          root_selection="gumbel", **kw)


def test_sequential_halving_schedule_by_hand():
    table = considered_visits(4, 8)
    # 4 children once each; then the best 2 twice each (8 / (log2(4) * 2) = 2 extra visits)
    assert table[4].tolist() == [0, 0, 0, 0, 1, 1, 2, 2]
    assert table[1].tolist() == list(range(8))  # one child takes every simulation
    assert table[2].tolist() == [0, 0, 1, 1, 2, 2, 3, 3]
    assert considered_visits(16, 100)[16, :16].tolist() == [0] * 16  # every considered child first


def test_halving_keeps_the_better_half_and_picks_the_best():
    root, fn = bandit([0.0, 1.0, 2.0, 3.0])
    out = search(root, fn, gumbel_settings(4, 8, max_considered=4), np.random.default_rng(0))
    assert out.visit_counts[0].tolist() == [1, 1, 3, 3]
    assert select_action(out, temperature=1.0).tolist() == [3]  # the search chose; temperature is ignored
    # improved policy: uniform prior, every child visited, rescaled q = [0, 1/3, 2/3, 1], scale (50 + 3) * 0.1
    z = (MAXVISIT_INIT + 3) * VALUE_SCALE * np.array([0, 1 / 3, 2 / 3, 1])
    np.testing.assert_allclose(out.improved_policy[0], np.exp(z) / np.exp(z).sum())


def test_value_scale_weighs_q_against_the_prior():
    """sigma(q) scales with value_scale: at 0 the prior alone picks and is the improved policy; at a
    tenth of mctx's 0.1 a strong prior outweighs the Q the halving found; at 0.1 Q wins."""
    prior = np.log([0.7, 0.1, 0.1, 0.1])
    root, fn = bandit([0.0, 1.0, 2.0, 3.0], prior_logits=prior)
    picks = {}
    for scale in (0.0, 0.01, 0.1):
        out = search(root, fn, gumbel_settings(4, 8, max_considered=4, value_scale=scale), np.random.default_rng(0))
        picks[scale] = select_action(out).tolist()[0]
        z = prior + (MAXVISIT_INIT + out.visit_counts[0].max()) * scale * out.root_q[0] / 3.0  # rescaled q = q / 3
        np.testing.assert_allclose(out.improved_policy[0], np.exp(z) / np.exp(z).sum(), rtol=1e-6)
    assert picks == {0.0: 0, 0.01: 0, 0.1: 3}
    with pytest.raises(ValueError, match="value_scale"):
        gumbel_settings(4, 8, value_scale=-0.1)


def test_value_scale_ramp_of_the_config():
    from emts.training.config import SearchConfig

    ramp = SearchConfig(value_scale=0.1, value_scale_start=0.02, value_scale_ramp_steps=40_000)
    assert [round(ramp.value_scale_at(t), 6) for t in (0, 20_000, 40_000, 90_000)] == [0.02, 0.06, 0.1, 0.1]
    assert SearchConfig(value_scale=0.05, value_scale_start=0.0).value_scale_at(0) == 0.05  # no ramp: constant


def test_only_the_considered_children_are_simulated():
    # prior favours children 0 and 1; with m = 2 the others are never visited, however good
    root, fn = bandit([0.0, 0.5, 9.0, 9.0], prior_logits=np.log([0.4, 0.4, 0.1, 0.1]))
    out = search(root, fn, gumbel_settings(4, 6, max_considered=2), np.random.default_rng(0))
    assert out.visit_counts[0].tolist() == [3, 3, 0, 0]
    assert select_action(out).tolist() == [1]


def test_completed_q_fills_unvisited_children_with_the_mixed_value():
    q = np.array([[1.0, 3.0, 0.0, 0.0]])
    visits = np.array([[1, 2, 0, 0]])
    prior = np.array([[0.1, 0.3, 0.2, 0.4]])
    valid = np.ones((1, 4), bool)
    raw = np.array([0.5])
    # v_mix = (0.5 + 3 * (0.1 * 1 + 0.3 * 3) / 0.4) / 4 = (0.5 + 7.5) / 4 = 2.0
    completed = np.array([1.0, 3.0, 2.0, 2.0])
    rescaled = (completed - 1.0) / 2.0
    np.testing.assert_allclose(completed_q(q, visits, prior, valid, raw)[0], (MAXVISIT_INIT + 2) * VALUE_SCALE * rescaled)
    # an invalid child neither sets the range nor gets a value
    valid2 = np.array([[True, True, True, False]])
    assert completed_q(q, visits, prior, valid2, raw)[0, 3] == 0.0


def test_gumbel_noise_explores_and_is_seeded():
    root, fn = bandit([1.0, 1.0, 1.0, 1.0])  # equal children: only the noise decides
    picks = {int(select_action(search(root, fn, gumbel_settings(4, 4, gumbel_scale=1.0), np.random.default_rng(s)))[0])
             for s in range(20)}
    assert len(picks) >= 3
    a = search(root, fn, gumbel_settings(4, 4, gumbel_scale=1.0), np.random.default_rng(7))
    b = search(root, fn, gumbel_settings(4, 4, gumbel_scale=1.0), np.random.default_rng(7))
    assert (a.chosen == b.chosen).all() and (a.visit_counts == b.visit_counts).all()


def test_invalid_children_are_never_chosen_and_bad_settings_are_refused():
    root, fn = bandit([5.0, 0.0, 1.0])
    root = root._replace(valid=np.array([[False, True, True]]))
    out = search(root, fn, gumbel_settings(3, 6), np.random.default_rng(0))
    assert out.visit_counts[0, 0] == 0 and select_action(out).tolist() == [2]
    with pytest.raises(ValueError, match="root_selection"):
        SearchSettings(root_selection="ucb")
    with pytest.raises(ValueError, match="gumbel_scale"):
        SearchSettings(gumbel_scale=-1.0)


def test_a_trained_agent_plans_with_a_gumbel_root(tmp_path):
    """Through the training stack (config -> SearchSettings -> Actor): a toy EMTS checkpoint
    loaded with ``search.root_selection=gumbel`` spreads 6 simulations over 6 distinct children
    (sequential halving's first phase), acts with one of them, and is greedy (g = 0) when evaluated."""
    import json

    from emts.config import from_dict, to_dict
    from emts.networks.muzero import MuZeroNet
    from emts.training import build
    from emts.api import load_agent
    from emts.training.config import TrainConfig
    from emts.training.presets import merge, preset_for
    from emts.training.toy import make_toy_env

    cfg = from_dict(TrainConfig, merge(preset_for("emts", "toy"), {"algo": "emts", "scenario": "toy"}))
    MuZeroNet(build.build_parts(cfg).network_config).save(tmp_path / "model.safetensors")
    (tmp_path / "state.json").write_text(json.dumps({"config": to_dict(cfg), "counters": {"env_steps": 0}}))
    agent = load_agent(tmp_path, {"search": {"root_selection": "gumbel", "num_simulations": 6}})
    env = make_toy_env(cfg.toy)
    obs, info = env.reset(seed=3)
    agent.reset(3)
    first = agent.act(obs, info)
    ex = agent.explain()
    assert sorted(ex["visits"].tolist()) == [0] * (len(ex["visits"]) - 6) + [1] * 6
    assert ex["visits"][ex["chosen"]] == 1
    agent.reset(3)
    np.testing.assert_array_equal(agent.act(obs, info), first)


def test_self_play_records_the_improved_policy_for_the_target():
    """A Gumbel config stores the improved policy with each decision (the replay spec says so);
    a pUCT config stores none."""
    from emts.config import from_dict
    from emts.training import build
    from emts.training.actor import Actor, search_settings
    from emts.training.config import TrainConfig
    from emts.training.presets import merge, preset_for
    from emts.training.selfplay import _record
    from emts.training.toy import make_toy_env
    from emts.networks.muzero import MuZeroNet
    from emts.observation import batched

    for root_selection in ("puct", "gumbel"):
        cfg = from_dict(TrainConfig, merge(preset_for("emts", "toy"), {
            "algo": "emts", "scenario": "toy", "search": {"root_selection": root_selection, "num_simulations": 4}}))
        parts = build.build_parts(cfg)
        actor = Actor(MuZeroNet(parts.network_config), parts.adapter, search_settings(cfg, parts.adapter))
        spec = build.replay_spec(cfg, parts, actor.k)
        assert spec.improved_policy == (root_selection == "gumbel")
        obs, info = make_toy_env(cfg.toy).reset(seed=1)
        o = batched(obs[None], np.array([info["speed_mps"]]))
        plan = actor.plan(o)
        rec = _record(plan, 0, o, spec)
        if root_selection == "gumbel":
            np.testing.assert_allclose(rec["improved_policy"].sum(), 1.0, rtol=1e-6)
        else:
            assert "improved_policy" not in rec and plan.improved_policy is None
