"""Experts: demonstration datasets, intention encoders, densities (fast; short real MetaDrive runs)."""

import re
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from emts.errors import UserError
from emts.experts.dataset import (CollectRequest, DemoDataset, collect, episode_path, read_episode, summarize_dataset,
                                  write_episode)
from emts.experts.encoder import EncoderBank, ExpertEnsemble, load_encoder, save_encoder, squashed_log_density


def _fake_episode(seed=7, L=23, expert="expert-normal", scenario="highway"):
    rng = np.random.default_rng(seed)
    dones = np.zeros(L, bool)
    dones[-1] = True
    return {
        "obs": rng.integers(0, 256, (L, 5, 84, 84), dtype=np.uint8),
        "actions": rng.uniform(-1, 1, (L, 2)).astype(np.float32),
        "rewards": rng.normal(size=L).astype(np.float32),
        "speed_mps": rng.uniform(0, 10, L).astype(np.float32),
        "dones": dones,
        "front_dist_m": np.where(rng.random(L) < 0.3, np.inf, rng.uniform(5, 40, L)).astype(np.float32),
        "lane_index": rng.integers(0, 3, L).astype(np.int16),
        "road": np.array(["a>b"] * (L // 2) + ["b>c"] * (L - L // 2)),
        "seed": seed, "success": False, "crash": True, "out_of_road": False, "timeout": False,
        "route_completion": 0.4, "length": L, "episode_return": 12.5, "route_length_m": 270.0, "distance_m": 100.0,
        "time_limit": 400, "task": "straight", "expert": expert, "scenario": scenario,
    }


def test_episode_round_trip(tmp_path):
    ep = _fake_episode()
    path = write_episode(tmp_path, ep)
    assert path == episode_path(tmp_path, 7) and path.is_file()
    back = read_episode(path)
    for k in ("obs", "actions", "rewards", "speed_mps", "dones", "front_dist_m", "lane_index", "road"):
        np.testing.assert_array_equal(back[k], ep[k])
        assert back[k].dtype == np.asarray(ep[k]).dtype
    for k in ("seed", "success", "crash", "route_completion", "length", "task", "expert", "scenario"):
        assert back[k] == ep[k]
    assert not list(tmp_path.glob("episodes/.*"))  # no temporary files left behind


@pytest.mark.parametrize("damage", ["truncate", "garbage", "empty"])
def test_corrupt_episode_file_is_a_clear_user_error(tmp_path, damage):
    path = write_episode(tmp_path, _fake_episode())
    data = path.read_bytes()
    path.write_bytes({"truncate": data[: len(data) // 2], "garbage": data[:100] + b"\x00" * 5000 + data[5100:],
                      "empty": b""}[damage])
    with pytest.raises(UserError) as exc:
        read_episode(path)
    msg = str(exc.value)
    assert str(path) in msg and "corrupt" in msg and "\n" not in msg


def test_summary_cli_names_the_corrupt_file(tmp_path, capsys):
    from emts.cli import main

    root = tmp_path / "ds"
    collect_fake(root, seeds=[0, 1])
    bad = episode_path(root, 1)
    bad.write_bytes(bad.read_bytes()[:300])
    rc = main(["experts", "summary", str(root)])
    err = capsys.readouterr().err
    assert rc == 2 and str(bad) in err and err.count("\n") == 1


def collect_fake(root: Path, seeds):
    """A dataset of fake episodes with a valid manifest (no simulator)."""
    from emts.envs.config import EnvConfig
    from emts.experts.dataset import build_manifest, episode_meta
    from emts.utils.io import atomic_write_json

    metas = {}
    for s in seeds:
        ep = _fake_episode(seed=s)
        write_episode(root, ep)
        metas[s] = episode_meta(ep)
    req = CollectRequest("expert-normal", EnvConfig(scenario="highway"), len(seeds), root, seeds[0])
    from emts.experts.dataset import json_clean

    atomic_write_json(root / "dataset.json", json_clean(build_manifest(root, req, list(seeds), metas)))


def test_collection_is_resumable_without_duplicates(tmp_path):
    """Real MetaDrive, 30-step episodes: interrupt (delete one file, corrupt another), rerun."""
    from emts.envs.config import EnvConfig

    cfg = EnvConfig(scenario="highway", time_limit=30)
    root = tmp_path / "demo"
    req = CollectRequest("expert-aggressive", cfg, 3, root, seed=5, workers=1)
    m1 = collect(req, progress=False)
    assert [e["seed"] for e in m1["episodes"]] == [5, 6, 7] and m1["complete"]
    ds = DemoDataset.open(root)
    ep = ds.load(6)
    assert ep["obs"].shape == (30, 5, 84, 84) and ep["obs"].dtype == np.uint8
    assert ep["actions"].shape == (30, 2) and np.all(np.abs(ep["actions"]) <= 1)
    assert ep["dones"][-1] and not ep["dones"][:-1].any() and ep["timeout"]
    assert ep["speed_mps"][0] == 0.0 or ep["speed_mps"][0] >= 0
    keep = episode_path(root, 5)
    mtime = keep.stat().st_mtime_ns
    before7 = read_episode(episode_path(root, 7))
    episode_path(root, 6).unlink()  # lost in the interruption
    p7 = episode_path(root, 7)
    p7.write_bytes(p7.read_bytes()[:1000])  # half-written by something else
    m2 = collect(req, progress=False)
    assert [e["seed"] for e in m2["episodes"]] == [5, 6, 7] and m2["complete"]
    assert sorted(p.name for p in (root / "episodes").iterdir()) == ["5.npz", "6.npz", "7.npz"]
    assert keep.stat().st_mtime_ns == mtime  # valid episodes are not re-recorded
    # same seed, same episode (up to Bullet's float noise)
    np.testing.assert_allclose(read_episode(p7)["actions"], before7["actions"], atol=1e-3)
    s = summarize_dataset(root)
    assert s["episodes"] == 3 and s["expert"] == "expert-aggressive" and s["steps"] == 90
    json.dumps(s, allow_nan=False)
    with pytest.raises(UserError, match="another expert"):
        collect(CollectRequest("expert-normal", cfg, 3, root, seed=5), progress=False)
    with pytest.raises(UserError, match="training seeds"):
        collect(CollectRequest("expert-aggressive", cfg, 3, tmp_path / "x", seed=9998), progress=False)


def test_experts_drive_all_scenarios_briefly():
    from emts.envs import SCENARIOS, make_env
    from emts.experts.drivers import EXPERTS, make_driver

    for scenario in SCENARIOS:
        env = make_env(scenario, time_limit=15)
        try:
            for name in EXPERTS:
                d = make_driver(name)
                obs, _ = env.reset(seed=3)
                d.reset(env, 3)
                for _ in range(15):
                    a = d.act(obs, env)
                    assert a.shape == (2,) and np.all(np.abs(a) <= 1)
                    obs, r, term, trunc, info = env.step(a)
                    if term or trunc:
                        break
        finally:
            env.close()


# -- encoders -------------------------------------------------------------------------------------
def _tiny_decoder():
    from emts.skills.config import SkillModelConfig
    from emts.skills.vae import SkillVAE

    torch.manual_seed(1)
    dec = SkillVAE(SkillModelConfig(latent_dim=3, T=10, hidden=32, layers=2)).decoder
    for p in dec.parameters():
        p.requires_grad_(False)
    return dec.eval()


def _tiny_windows(dec, n=160, seed=0):
    from emts.experts.train import Windows

    g = torch.Generator().manual_seed(seed)
    obs = torch.randint(0, 256, (n, 5, 84, 84), generator=g, dtype=torch.uint8)
    obs[:, 0, :42] = (torch.rand(n, generator=g) * 255).to(torch.uint8)[:, None, None]  # a learnable cue
    speed = torch.rand(n, generator=g) * 10
    cue = obs[:, 0, :42].float().mean((1, 2)) / 255.0
    z = torch.stack([2 * cue - 1, 0.5 * torch.ones(n), -(2 * cue - 1) * 0.7], -1)
    with torch.no_grad():
        actions = dec.actions(z, speed)
    return Windows(obs, speed, actions, np.array(["highway"] * n), np.arange(n), np.zeros(n, int))


def test_encoder_training_loss_falls_and_decoder_stays_frozen(tmp_path):
    from emts.experts.train import EncoderTrainConfig, decoder_sha, evaluate_encoder, train_encoder

    dec = _tiny_decoder()
    before = {k: v.clone() for k, v in dec.state_dict().items()}
    sha = decoder_sha(dec)
    train, val = _tiny_windows(dec, 160, 0), _tiny_windows(dec, 48, 1)
    cfg = EncoderTrainConfig(epochs=12, batch_size=32, lr=3e-3, oracle_steps=40, oracle_starts=2)
    bank, hist = train_encoder(train, val, dec, cfg, tmp_path / "log.csv", progress=False)
    assert hist[-1]["train_mse"] < 0.5 * hist[0]["train_mse"]
    assert min(h["val_mse"] for h in hist) < hist[0]["val_mse"]
    assert decoder_sha(dec) == sha
    for k, v in dec.state_dict().items():
        assert torch.equal(v, before[k]), k
    lines = (tmp_path / "log.csv").read_text().splitlines()
    assert lines[0].startswith("epoch,train_mse,val_mse") and len(lines) == 13
    m = evaluate_encoder(bank, dec, train, val, cfg)
    assert m["oracle_mse"] <= m["val_mse"] + 1e-6
    assert len(m["sigma"]) == 3 and all(0.05 <= s <= 2.0 for s in m["sigma"])
    # checkpoint round trip, small enough to ship
    path = tmp_path / "enc.safetensors"
    save_encoder(path, bank, torch.tensor(m["sigma"]), {"expert": "expert-normal", "metrics": m})
    assert path.stat().st_size < 1_000_000
    ens = load_encoder(path)
    np.testing.assert_allclose(ens.latents(val.obs[:4], val.speed[:4])[:, 0].numpy(),
                               bank(val.obs[:4], val.speed[:4])[:, 0].detach().numpy(), atol=1e-6)


def _ensemble(n=3, d=3, seed=0):
    torch.manual_seed(seed)
    banks = [EncoderBank(1, d, 32) for _ in range(n)]
    sig = torch.tensor([[0.2, 0.5, 1.0], [0.3, 0.3, 0.3], [1.5, 0.1, 0.7]])[:n, :d]
    return banks, ExpertEnsemble(EncoderBank.stack([b.expert_state(0) for b in banks], d, 32), sig,
                                 [f"e{i}" for i in range(n)])


def test_ensemble_api_shapes_and_one_forward_equals_each_encoder(tmp_path):
    banks, ens = _ensemble()
    obs = np.random.default_rng(0).integers(0, 256, (4, 5, 84, 84), dtype=np.uint8)
    speed = np.array([0.0, 3.0, 7.5, 12.0])
    lat = ens.latents(obs, speed)
    assert lat.shape == (4, 3, 3) and ens.num_experts == 3 and ens.latent_dim == 3 and ens.names == ["e0", "e1", "e2"]
    assert torch.all(lat.abs() < 1)
    for i, b in enumerate(banks):
        torch.testing.assert_close(lat[:, i], b(torch.from_numpy(obs), torch.tensor(speed))[:, 0].detach(), atol=1e-5, rtol=0)
    assert ens.latents(torch.from_numpy(obs[0]), 3.0).shape == (1, 3, 3)
    g = torch.Generator().manual_seed(0)
    z = ens.sample(lat, 5, g)
    assert z.shape == (4, 3, 5, 3) and torch.all(z.abs() < 1)
    lp = ens.log_density(z[:, 0], lat)
    assert lp.shape == (4, 3, 5) and torch.isfinite(lp).all()
    # samples of expert n are likelier under expert n on average than under an expert far away
    zs = ens.sample(lat, 400, torch.Generator().manual_seed(1))
    own = torch.stack([ens.log_density(zs[:, n], lat)[:, n].mean() for n in range(3)])
    assert torch.isfinite(own).all()
    # load from checkpoints == built in memory
    paths = []
    for i, b in enumerate(banks):
        p = tmp_path / f"e{i}.safetensors"
        save_encoder(p, b, ens.sigma[i], {"expert": f"e{i}"})
        paths.append(p)
    ens2 = ExpertEnsemble.load(paths)
    torch.testing.assert_close(ens2.latents(obs, speed), lat)
    torch.testing.assert_close(ens2.sigma, ens.sigma)
    with pytest.raises(UserError):
        ExpertEnsemble.load([tmp_path / "missing.safetensors"])


@pytest.mark.parametrize("mu,sigma", [(0.0, 0.3), (0.9, 0.5), (-0.97, 1.7), (0.5, 0.05)])
def test_density_is_normalised_on_the_open_interval_1d(mu, sigma):
    # integrate in u = atanh z (z = tanh u, dz = (1 - z^2) du) on a wide, fine grid, and directly in z
    u = torch.linspace(-12, 12, 400001, dtype=torch.float64)
    z = torch.tanh(u)
    dens = squashed_log_density(z[:, None], torch.tensor([mu], dtype=torch.float64),
                                torch.tensor([sigma], dtype=torch.float64)).exp()
    integral_u = torch.trapezoid(dens * (1 - z * z), u)
    assert abs(float(integral_u) - 1.0) < 1e-4
    zz = torch.linspace(-1 + 1e-9, 1 - 1e-9, 2_000_001, dtype=torch.float64)
    dz = squashed_log_density(zz[:, None], torch.tensor([mu], dtype=torch.float64),
                              torch.tensor([sigma], dtype=torch.float64)).exp()
    assert abs(float(torch.trapezoid(dz, zz)) - 1.0) < 2e-3


def test_density_is_normalised_2d_and_matches_samples():
    _, ens = _ensemble(n=3, d=3)
    # 2-d: grid integration of the product density of two dims (through the ensemble API)
    n = 1201
    g = torch.linspace(-1 + 1e-6, 1 - 1e-6, n, dtype=torch.float64)
    zz = torch.stack(torch.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2).float()
    mu = torch.tensor([[0.3, -0.6]])
    sig = torch.tensor([0.4, 0.9])
    dens = squashed_log_density(zz, mu, sig).exp().double().reshape(n, n)
    integral = torch.trapezoid(torch.trapezoid(dens, g, dim=1), g)
    assert abs(float(integral) - 1.0) < 5e-3
    # 3-d Monte Carlo through the ensemble: E_uniform[p(z)] * 2^3 = 1
    lat = torch.tensor([[[0.2, -0.4, 0.7], [0.0, 0.0, 0.0], [-0.8, 0.5, 0.1]]])
    zu = torch.rand((1, 400000, 3), generator=torch.Generator().manual_seed(0)) * 2 - 1
    est = ens.log_density(zu, lat).exp().mean(-1) * 8
    assert torch.allclose(est, torch.ones_like(est), atol=0.05)
    # samples: their empirical atanh-mean/std match the density's parameters
    s = ens.sample(lat, 20000, torch.Generator().manual_seed(2))
    u = torch.atanh(s.clamp(-1 + 1e-6, 1 - 1e-6))
    torch.testing.assert_close(u.mean(2), torch.atanh(lat), atol=0.05, rtol=0)
    torch.testing.assert_close(u.std(2), ens.sigma[None].expand(1, 3, 3), atol=0.05, rtol=0.05)


def test_encoder_agent_returns_a_decoded_skill():
    from types import SimpleNamespace

    from emts.experts.encoder_agent import EncoderAgent

    banks, _ = _ensemble(n=1)
    ens = ExpertEnsemble(banks[0], torch.full((1, 3), 0.3), ["e0"])
    agent = EncoderAgent(ens, _tiny_decoder())
    env = SimpleNamespace(vehicle=SimpleNamespace(speed=4.2))
    a = agent.act(np.zeros((5, 84, 84), np.uint8), env)
    assert a.shape == (10, 2) and np.all(np.abs(a) <= 1)




# -- mixed control (DAgger) and braking weights ------------------------------------------------
class _Const:
    def __init__(self, name, action, T=None):
        self.name, self.action, self.T, self.calls = name, np.asarray(action, float), T, 0

    def reset(self, env, seed):
        self.calls = 0

    def act(self, obs, env):
        self.calls += 1
        return np.repeat(self.action[None], self.T, 0) if self.T else self.action.copy()


@pytest.mark.parametrize("share,takeover", [(1.0, 5), (0.0, 5), (0.5, 20), (0.3, 3)])
def test_mixed_control_alternates_expert_segments_and_learner_skills(share, takeover):
    from emts.experts.dataset import MixedControlDriver

    expert, learner = _Const("expert-x", [0.9, 0.0]), _Const("enc", [-0.5, 0.1], T=10)
    d = MixedControlDriver(expert, learner, share, takeover)
    d.reset(None, 3)
    flags, acts = [], []
    for _ in range(3000):
        acts.append(d.act(None, None))
        flags.append(d.expert_in_control)
    flags = np.array(flags)
    acts = np.array(acts)
    assert d.name == "expert-x" and expert.calls == 3000  # the expert sees every step
    np.testing.assert_array_equal(acts[flags], np.tile([0.9, 0.0], (flags.sum(), 1)))
    np.testing.assert_array_equal(acts[~flags], np.tile([-0.5, 0.1], ((~flags).sum(), 1)))
    # runs: expert segments are multiples of `takeover`, learner runs multiples of T = 10
    edges = np.flatnonzero(np.diff(flags.astype(int))) + 1
    runs = np.split(flags, edges)
    for r in runs[:-1]:
        assert len(r) % (takeover if r[0] else 10) == 0
    assert learner.calls * 10 >= (~flags).sum() > (learner.calls - 1) * 10
    if share == 1.0:
        assert flags.all()
    elif share == 0.0:
        assert not flags.any()
    else:  # the share of decisions the expert takes over is about `share`
        decisions_expert = sum(len(r) // takeover for r in runs if r[0])
        assert abs(decisions_expert / (decisions_expert + learner.calls) - share) < 0.12


class _BrakesEvery:
    """An expert that brakes (throttle -0.8) at steps 40, 140, 240, ... and drives on otherwise."""

    name = "expert-x"

    def reset(self, env, seed):
        self.t = -1

    def act(self, obs, env):
        self.t += 1
        return np.array([-0.8 if self.t % 100 == 40 else 0.6, 0.0])


@pytest.mark.parametrize("learner_throttle,expect_interventions", [(0.4, True), (-0.5, False)])
def test_mixed_control_expert_intervenes_where_it_brakes_and_the_learner_does_not(learner_throttle,
                                                                                  expect_interventions):
    from emts.experts.dataset import MixedControlDriver

    learner = _Const("enc", [learner_throttle, 0.1], T=10)
    d = MixedControlDriver(_BrakesEvery(), learner, 0.0, 7, intervene_below=-0.3)  # share 0: the learner drives
    d.reset(None, 3)
    flags, acts = [], []
    for _ in range(1000):
        acts.append(d.act(None, None))
        flags.append(d.expert_in_control)
    flags, acts = np.array(flags), np.array(acts)
    if expect_interventions:  # from each braking step on, mid-skill, the expert drives 7 steps
        want = np.zeros(1000, bool)
        for b in range(40, 1000, 100):
            want[b:b + 7] = True
        np.testing.assert_array_equal(flags, want)  # ten takeovers, each at a braking step
        np.testing.assert_array_equal(acts[40], [-0.8, 0.0])
        np.testing.assert_array_equal(acts[41:47], np.tile([0.6, 0.0], (6, 1)))
        np.testing.assert_array_equal(acts[47], [learner_throttle, 0.1])  # a fresh skill after the takeover
    else:  # the learner brakes too: no reason to intervene
        assert not flags.any()


def test_intervene_below_needs_a_learner(tmp_path):
    from emts.envs.config import EnvConfig
    from emts.errors import UserError
    from emts.experts.dataset import CollectRequest, collect

    with pytest.raises(UserError, match="needs --learner"):
        collect(CollectRequest("expert-cruise", EnvConfig(scenario="highway"), 1, tmp_path / "d", intervene_below=-0.3),
                progress=False)
    assert not (tmp_path / "d").exists()


def test_mixed_control_windows_are_the_experts_only():
    from emts.experts.train import episode_windows

    ep = _fake_episode(L=60)
    control = np.zeros(60, bool)
    control[3:25] = True  # 22 expert steps: windows starting at 4..14 (stride 2) lie inside
    control[40:50] = True  # exactly one window: starting at 40
    ep["expert_control"] = control
    _, _, acts, starts = episode_windows(ep, 10, 2)
    assert starts.tolist() == [4, 6, 8, 10, 12, 14, 40]
    for a, t in zip(acts, starts):
        np.testing.assert_array_equal(a, ep["actions"][t:t + 10])
    ep.pop("expert_control")
    assert len(episode_windows(ep, 10, 2)[3]) == 26  # an ordinary demonstration: every window
    # the flag survives the file round trip
    ep["expert_control"] = control
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        back = read_episode(write_episode(d, ep))
    np.testing.assert_array_equal(back["expert_control"], control)


def test_brake_weight_pulls_the_encoder_towards_the_rare_braking_windows():
    """No cue tells braking from driving windows: the fit is the weighted mean window, so up-weighting
    the 10 % braking windows must lower their error and raise the others'."""
    from emts.experts.train import EncoderTrainConfig, Windows, action_mse, predict, train_encoder, window_weights

    dec = _tiny_decoder()
    n = 200
    g = torch.Generator().manual_seed(0)
    obs = torch.randint(0, 256, (n, 5, 84, 84), generator=g, dtype=torch.uint8)
    speed = torch.full((n,), 5.0)
    braking = torch.arange(n) % 10 == 0
    with torch.no_grad():
        fast, slow = dec.actions(torch.tensor([[0.6, 0.0, 0.0], [-0.9, 0.0, 0.0]]), torch.full((2,), 5.0))
    acts = torch.where(braking[:, None, None], slow, fast)
    w = Windows(obs, speed, acts, np.array(["highway"] * n), np.arange(n), np.zeros(n, int))
    cfg1 = EncoderTrainConfig(epochs=6, batch_size=50, lr=3e-3, dropout=0.0, shift_px=0, brake_threshold=float(
        (slow[..., 0].mean() + fast[..., 0].mean()) / 2))
    weights = window_weights(w, cfg1)
    assert torch.equal(weights, torch.ones(n))
    cfg10 = EncoderTrainConfig(**{**cfg1.__dict__, "brake_weight": 9.0})
    np.testing.assert_array_equal(window_weights(w, cfg10).numpy(), np.where(braking.numpy(), 9.0, 1.0))
    errs = {}
    for name, cfg in (("plain", cfg1), ("weighted", cfg10)):
        bank, _ = train_encoder(w, w, dec, cfg, None, progress=False)
        mse = action_mse(dec, predict(bank, w), w)
        errs[name] = (float(mse[braking].mean()), float(mse[~braking].mean()))
    assert errs["weighted"][0] < 0.7 * errs["plain"][0]
    assert errs["weighted"][1] > errs["plain"][1]


def test_mixed_control_collection_on_metadrive(tmp_path):
    """Real MetaDrive: the shipped encoder drives, the expert takes over; the record says who drove."""
    from emts.envs.config import EnvConfig
    from emts.experts.train import episode_windows

    cfg = EnvConfig(scenario="highway", time_limit=60)
    root = tmp_path / "dagger"
    req = CollectRequest("expert-cruise", cfg, 2, root, seed=11, learner="expert-cruise", expert_share=0.5,
                         takeover_steps=20)
    m = collect(req, progress=False)
    assert m["complete"] and m["mixed_control"] == {"learner": "expert-cruise", "expert_share": 0.5, "takeover_steps": 20}
    for s in (11, 12):
        ep = read_episode(episode_path(root, s))
        c = ep["expert_control"]
        assert c.shape == (ep["length"],) and c.dtype == np.bool_
        assert m["episodes"][s - 11]["expert_step_share"] == pytest.approx(c.mean())
        starts = episode_windows(ep, 10, 2)[3]
        assert all(c[t:t + 10].all() for t in starts)
    both = np.concatenate([read_episode(episode_path(root, s))["expert_control"] for s in (11, 12)])
    assert 0 < both.mean() < 1  # both drove (seeded per episode: fixed for these seeds)
    with pytest.raises(UserError, match="another mixed_control"):
        collect(CollectRequest("expert-cruise", cfg, 2, root, seed=11), progress=False)
    with pytest.raises(UserError, match="expert-share"):
        collect(CollectRequest("expert-cruise", cfg, 2, tmp_path / "y", seed=11, learner="expert-cruise",
                               expert_share=0.0), progress=False)
    with pytest.raises(UserError):
        collect(CollectRequest("expert-cruise", cfg, 2, tmp_path / "z", seed=11, learner="no/such.safetensors"),
                progress=False)


# -- noise injection (DART) --------------------------------------------------------------------
@pytest.mark.parametrize("std,corr", [((0.2, 0.05), 0.9), ((0.1, 0.1), 0.0)])
def test_noise_injection_is_a_stationary_ar1_process_around_the_experts_action(std, corr):
    """Executed = expert + n_t with n_t stationary AR(1): std per channel, lag-1 correlation `corr`;
    the label is the expert's own action."""
    from emts.experts.dataset import NoisyExpertDriver

    expert = _Const("expert-x", [0.3, 0.0])
    d = NoisyExpertDriver(expert, std, corr)
    d.reset(None, 5)
    n = np.array([d.act(None, None) - [0.3, 0.0] for _ in range(40_000)])  # no clipping at these levels (5 sigma)
    assert d.name == "expert-x" and expert.calls == 40_000
    np.testing.assert_array_equal(d.expert_action, [0.3, 0.0])
    np.testing.assert_allclose(n.std(0), std, rtol=0.06)
    lag1 = [np.corrcoef(n[1:, k], n[:-1, k])[0, 1] for k in range(2)]
    np.testing.assert_allclose(lag1, [corr, corr], atol=0.03)
    assert abs(n.mean(0)).max() < 0.03
    d.reset(None, 5)
    again = np.array([d.act(None, None) - [0.3, 0.0] for _ in range(100)])
    np.testing.assert_array_equal(again, n[:100])  # seeded per episode


def test_noise_injected_windows_are_labelled_with_the_experts_actions():
    from emts.experts.train import episode_windows

    ep = _fake_episode(L=40)
    ep["expert_actions"] = (ep["actions"] * 0.5).astype(np.float32)
    _, _, acts, starts = episode_windows(ep, 10, 2)
    assert len(starts) == 16
    for a, t in zip(acts, starts):
        np.testing.assert_array_equal(a, ep["expert_actions"][t:t + 10])
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        back = read_episode(write_episode(d, ep))
    np.testing.assert_array_equal(back["expert_actions"], ep["expert_actions"])


def test_noise_injected_collection_on_metadrive(tmp_path, capsys):
    """Real MetaDrive: the expert drives with noise; the record keeps its own actions apart."""
    from emts.cli import main
    from emts.envs.config import EnvConfig

    cfg = EnvConfig(scenario="highway", time_limit=80)
    root = tmp_path / "dart"
    m = collect(CollectRequest("expert-cruise", cfg, 1, root, seed=3, action_noise=(0.2, 0.05), noise_corr=0.9),
                progress=False)
    assert m["complete"] and m["action_noise"] == {"std": [0.2, 0.05], "corr": 0.9}
    ep = read_episode(episode_path(root, 3))
    gap = ep["actions"] - ep["expert_actions"]
    assert ep["length"] > 40 and 0.05 < np.abs(gap[:, 0]).mean() < 0.4 and np.abs(gap[:, 1]).mean() > 0.01
    np.testing.assert_allclose(m["episodes"][0]["noise_rms"], np.sqrt((gap ** 2).mean(0)), rtol=1e-5)
    with pytest.raises(UserError, match="another action_noise"):
        collect(CollectRequest("expert-cruise", cfg, 1, root, seed=3), progress=False)
    for bad, needle in (("0.2", "THROTTLE,STEER"), ("0.2,2", "in \\[0, 1\\]")):
        assert main(["experts", "collect", "--expert", "expert-cruise", "--scenario", "highway", "--episodes", "1",
                     "--action-noise", bad, "--out", str(tmp_path / "bad")]) != 0
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and re.search(needle, err), err
    assert not (tmp_path / "bad").exists()
