"""Skill VAE: shapes, KL, training, checkpoints, shipped default, coverage, CLI."""

import csv
import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from emts.config import from_dict
from emts.errors import UserError
from emts.motion.bicycle import DEFAULT_PARAMS, initial_state, rollout_torch
from emts.motion.library import FAMILY_INDEX, LibraryConfig, build_library
from emts.skills.config import SkillModelConfig, SkillTrainConfig
from emts.skills.vae import (DEFAULT_CHECKPOINT, SkillVAE, kl_standard_normal, load_default_decoder,
                             load_default_model, load_skill_model, save_skill_model)

TINY = SkillModelConfig(latent_dim=3, T=10, hidden=32, layers=2)


@pytest.fixture(scope="module")
def lib():
    return build_library(LibraryConfig(density=0.06, solver_iters=20))


def test_encoder_decoder_shapes_and_consistency():
    torch.manual_seed(0)
    model = SkillVAE(TINY)
    B = 7
    acts = torch.rand(B, 10, 2) * 2 - 1
    v0 = torch.rand(B) * 20
    states = rollout_torch(initial_state(v0), acts)
    mean, logvar = model.encoder(acts, states, v0)
    assert mean.shape == (B, 3) and logvar.shape == (B, 3)
    z = model.encode(acts, states, v0)
    assert z.shape == (B, 3) and z.abs().max() < 1
    a_hat, s_hat = model.decoder.decode(z, v0)
    assert a_hat.shape == (B, 10, 2) and s_hat.shape == (B, 10, 4)
    assert a_hat.abs().max() <= 1
    torch.testing.assert_close(s_hat, rollout_torch(initial_state(v0), a_hat, model.params))
    # z outside the box is clipped onto it
    big = torch.full((B, 3), 5.0)
    torch.testing.assert_close(model.decoder.decode(big, v0)[0], model.decoder.decode(torch.ones(B, 3), v0)[0])
    with pytest.raises(ValueError):
        model.decoder.decode(torch.zeros(B, 4), v0)


def test_kl_matches_torch_distributions():
    torch.manual_seed(1)
    mean, logvar = torch.randn(50, 3), torch.randn(50, 3)
    q = torch.distributions.Normal(mean, (0.5 * logvar).exp())
    p = torch.distributions.Normal(torch.zeros(3), torch.ones(3))
    ref = torch.distributions.kl_divergence(q, p).sum(-1)
    torch.testing.assert_close(kl_standard_normal(mean, logvar), ref)
    assert kl_standard_normal(torch.zeros(2, 3), torch.zeros(2, 3)).abs().max() < 1e-7


def _tiny_train(lib, out, epochs=16, seed=0):
    from emts.skills.train import train

    cfg = from_dict(SkillTrainConfig, {"model": dataclasses.asdict(TINY), "epochs": epochs, "batch_size": 256,
                                       "lr": 5e-3, "kl_warmup_epochs": 1, "eval_every": 8, "seed": seed})
    return train(cfg, lib, out, progress=False, log=lambda m: None)


def test_tiny_training_reduces_loss_and_writes_artifacts(lib, tmp_path):
    model, metrics = _tiny_train(lib, tmp_path)
    rows = list(csv.DictReader(open(tmp_path / "losses.csv")))
    assert len(rows) == 16
    first, last = float(rows[0]["loss"]), float(rows[-1]["loss"])
    assert last < 0.6 * first, (first, last)
    assert float(rows[-1]["ade_m"]) < float(rows[0]["ade_m"])
    assert rows[-1]["val_ade_m"] != ""
    for name in ("skill_vae.safetensors", "metrics.json", "config.json", "run_info.json"):
        assert (tmp_path / name).is_file(), name
    assert list((tmp_path / "tb").iterdir())
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert set(m["heldout"]["families"]) <= set(lib.family_names)
    loaded = load_skill_model(tmp_path / "skill_vae.safetensors")
    assert not loaded.training
    z = torch.rand(5, 3) * 2 - 1
    v0 = torch.linspace(2, 20, 5)
    with torch.no_grad():
        torch.testing.assert_close(loaded.decoder.decode(z, v0)[1], model.decoder.decode(z, v0)[1])


def test_training_is_reproducible_from_seed(lib, tmp_path):
    a, _ = _tiny_train(lib, None, epochs=2, seed=3)
    b, _ = _tiny_train(lib, None, epochs=2, seed=3)
    c, _ = _tiny_train(lib, None, epochs=2, seed=4)
    sa, sb, sc = a.state_dict(), b.state_dict(), c.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not all(torch.equal(sa[k], sc[k]) for k in sa)


def test_corrupt_and_mismatched_checkpoints_raise_user_errors(tmp_path):
    from emts.utils.io import save_checkpoint

    with pytest.raises(UserError, match="not found"):
        load_skill_model(tmp_path / "nope.safetensors")
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"\x00garbage" * 10)
    with pytest.raises(UserError, match="corrupt"):
        load_skill_model(bad)
    model = SkillVAE(TINY)
    # metadata claims latent_dim=4 but the tensors are for 3
    wrong = tmp_path / "wrong.safetensors"
    meta = {"kind": "skill_vae", "model": {**dataclasses.asdict(TINY), "latent_dim": 4}, "bicycle": DEFAULT_PARAMS.to_dict()}
    save_checkpoint(wrong, model.state_dict(), meta)
    with pytest.raises(UserError, match="shape"):
        load_skill_model(wrong)
    other = tmp_path / "other.safetensors"
    save_checkpoint(other, model.state_dict(), {"kind": "expert_encoder"})
    with pytest.raises(UserError, match="expected a 'skill_vae'"):
        load_skill_model(other)
    missing = tmp_path / "missing.safetensors"
    sd = {k: v for k, v in model.state_dict().items() if not k.startswith("decoder")}
    save_checkpoint(missing, sd, {"kind": "skill_vae", "model": dataclasses.asdict(TINY), "bicycle": DEFAULT_PARAMS.to_dict()})
    with pytest.raises(UserError, match="does not match"):
        load_skill_model(missing)
    nan = tmp_path / "nan.safetensors"
    sd = model.state_dict()
    sd["decoder.net.0.weight"] = torch.full_like(sd["decoder.net.0.weight"], float("nan"))
    save_skill_model(model, nan)
    from emts.utils.io import load_checkpoint

    t, m = load_checkpoint(nan)
    save_checkpoint(nan, sd, m)
    with pytest.raises(UserError, match="NaN"):
        load_skill_model(nan)


def test_shipped_default_loads_and_matches_package_bicycle():
    assert DEFAULT_CHECKPOINT.is_file() and DEFAULT_CHECKPOINT.stat().st_size < 2_000_000
    dec = load_default_decoder()
    assert not dec.training and not any(p.requires_grad for p in dec.parameters())
    assert dec.params == DEFAULT_PARAMS, "shipped decoder was trained with other bicycle parameters"
    z = torch.rand(1000, dec.latent_dim) * 2 - 1
    v0 = torch.rand(1000) * 22
    with torch.no_grad():
        a, s = dec.decode(z, v0)
    assert a.shape == (1000, dec.T, 2) and s.shape == (1000, dec.T, 4)
    assert torch.isfinite(s).all()
    metrics = json.loads((DEFAULT_CHECKPOINT.parent / "metrics.json").read_text())
    assert metrics["heldout"]["overall"]["ade_m"] <= 0.2 and metrics["heldout"]["overall"]["fde_m"] <= 0.5


def test_shipped_decoder_reaches_keep_lane_change_lane_brake_turn(lib):
    from emts.skills.evaluate import REQUIRED_BEHAVIOURS, coverage, reachable_behaviours

    model = load_default_model()
    fams = sorted({FAMILY_INDEX[f] for group in REQUIRED_BEHAVIOURS.values() for f in group})
    sub = lib.subset(np.flatnonzero(np.isin(lib.family, fams)))
    cov = coverage(model, sub, n_latents=1024, max_trajectories=240, seed=0)
    reach = reachable_behaviours(cov, tol=0.25, min_share=0.8)
    assert all(reach.values()), (reach, {f: cov["families"][f] for f in cov["families"]})
    # and an untrained decoder does not reach them: the check can fail
    untrained = SkillVAE(model.cfg)
    cov0 = coverage(untrained, sub, n_latents=256, max_trajectories=120, seed=0)
    assert not all(reachable_behaviours(cov0, tol=0.25, min_share=0.8).values())


def test_shipped_reconstruction_on_fresh_library(lib):
    from emts.skills.evaluate import reconstruction_errors

    rec = reconstruction_errors(load_default_model(), lib)
    assert rec["overall"]["ade_m"] <= 0.2 and rec["overall"]["fde_m"] <= 0.5


def test_bench_and_cli_errors(tmp_path, capsys):
    from emts.skills.cli import main
    from emts.skills.evaluate import bench_decode

    r = bench_decode(load_default_model(), n=1000, repeats=3)
    assert r["decode_ms_median"] > 0 and r["n_latents"] == 1000
    assert main(["skills", "eval", "--checkpoint", str(tmp_path / "missing.safetensors")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: checkpoint not found")


def test_cli_starts_without_torch():
    code = ("import sys, argparse; from emts.skills import cli; p = argparse.ArgumentParser(); "
            "s = p.add_subparsers(); cli.register(s); cli.register_bench(s.add_parser('bench').add_subparsers()); "
            "print('torch' in sys.modules, 'metadrive' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["False", "False"]


@pytest.mark.slow  # ~5 s of matplotlib rendering (more on a loaded machine)
def test_plots_are_written(lib, tmp_path):
    from emts.skills.plots import plot_all

    torch.manual_seed(0)
    paths = plot_all(SkillVAE(TINY).eval(), lib, tmp_path, test_lib=lib.subset(np.arange(200)))
    assert [p.name for p in paths] == ["library_families.png", "latent_space.png", "latent_traversal.png",
                                       "reconstructions.png"]
    for p in paths:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 10_000
