"""Minari datasets: `emts experts collect --format minari` on MetaDrive's highway, a round trip
through minari's own loader compared field by field with the npz, emts's readers (encoder
training, EfficientImitate) get identical data and an identical encoder from either copy, and
bad datasets or folders get one-line errors."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from emts.errors import UserError

from cli_helpers import run_cli, one_line_error

DATASET_ID = "emts/highway-expert-aggressive-v0"


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    """Three 30-step expert-aggressive episodes: (npz dir, Minari datasets root)."""
    out = tmp_path_factory.mktemp("demos") / "aggressive"
    r = run_cli("experts", "collect", "--expert", "expert-aggressive", "--scenario", "highway", "--episodes", "3",
                "--out", str(out), "--env.time_limit", "30", "--format", "minari")
    assert r.returncode == 0, r.stderr[-3000:]
    assert DATASET_ID in r.stdout
    return out, out / "minari"


def test_round_trip_through_minaris_own_loader(demos, monkeypatch):
    import minari
    import torch

    from emts.experts.dataset import DemoDataset
    from emts.experts.encoder import resolve_decoder

    npz, root = demos
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    ds = minari.load_dataset(DATASET_ID)
    src = DemoDataset.open(npz)
    assert ds.total_episodes == len(src) == 3 and ds.total_steps == sum(e["length"] for e in src.episodes)
    assert ds.storage.metadata["emts"]["expert"] == "expert-aggressive" and ds.storage.metadata["emts"]["scenario"] == "highway"
    metas = list(ds.storage.get_episode_metadata(range(3)))
    decoder = resolve_decoder(None)
    T = decoder.horizon
    for ep, meta, seed in zip(ds.iterate_episodes(), metas, src.seeds):
        e = src.load(seed)
        L = e["length"]
        assert meta["seed"] == seed and meta["emts_success"] == e["success"] and meta["emts_task"] == e["task"]
        assert meta["emts_route_completion"] == e["route_completion"] and meta["emts_timeout"] == e["timeout"]
        assert ep.observations.dtype == np.uint8 and ep.observations.shape == (L + 1, 5, 84, 84)
        np.testing.assert_array_equal(ep.observations[:L], e["obs"])  # lossless (no JPEG)
        np.testing.assert_array_equal(ep.observations[L], e["final_obs"])
        np.testing.assert_array_equal(ep.actions, e["actions"])
        np.testing.assert_array_equal(ep.rewards, e["rewards"])
        np.testing.assert_array_equal(ep.terminations | ep.truncations, e["dones"])
        assert ep.truncations[-1] == e["timeout"] and ep.terminations[-1] == (not e["timeout"])
        inf = ep.infos
        assert all(len(v) == L + 1 for v in inf.values())
        assert {x.decode() for x in inf["expert"]} == {"expert-aggressive"}
        np.testing.assert_array_equal(inf["speed_mps"], np.append(e["speed_mps"], e["final_speed_mps"]))
        np.testing.assert_array_equal(inf["heading_rad"], np.append(e["heading_rad"], e["final_heading_rad"]))
        np.testing.assert_array_equal(inf["front_dist_m"][1:], e["front_dist_m"])
        np.testing.assert_array_equal(inf["lane_index"][1:], e["lane_index"])
        assert [x.decode() for x in inf["road"][1:]] == list(e["road"])
        # the best-fit latent: defined where a full window exists, and at least as good as the box centre
        z = inf["best_fit_latent"]
        assert z.shape == (L + 1, 3) and np.isfinite(z[:L - T + 1]).all() and np.isnan(z[L - T + 1:]).all()
        acts = torch.from_numpy(np.stack([e["actions"][t:t + T] for t in range(L - T + 1)]))
        v0 = torch.from_numpy(e["speed_mps"][:L - T + 1])
        fit = (decoder.actions(torch.from_numpy(z[:L - T + 1]), v0) - acts).pow(2).mean((-1, -2))
        centre = (decoder.actions(torch.zeros(L - T + 1, 3), v0) - acts).pow(2).mean((-1, -2))
        assert torch.all(fit <= centre + 1e-6) and fit.mean() < 0.5 * centre.mean()


def test_emts_reads_the_minari_copy_as_the_npz(demos):
    from emts.experts.dataset import DemoDataset
    from emts.experts.demos import load_demonstrations

    npz, root = demos
    src = DemoDataset.open(npz)
    for where in (root, root / DATASET_ID, root / DATASET_ID / "data"):
        m = load_demonstrations(where)
        assert (m.expert, m.scenario, m.seeds, len(m)) == (src.expert, src.scenario, src.seeds, len(src))
        for seed in src.seeds:
            a, b = m.load(seed), src.load(seed)
            assert set(a) - set(b) == {"best_fit_latent"}
            for k, v in b.items():
                assert np.array_equal(np.asarray(a[k]), np.asarray(v)) and np.asarray(a[k]).dtype == np.asarray(v).dtype, k


def test_encoder_from_the_minari_copy_equals_the_one_from_npz(demos, tmp_path):
    import torch

    from emts.experts.encoder import resolve_decoder
    from emts.experts.train import EncoderTrainConfig, load_windows, train_encoder

    npz, root = demos
    cfg = EncoderTrainConfig(epochs=2, batch_size=16, hidden=16, val_share=0.34, stride=3, seed=3)
    decoder = resolve_decoder(None)
    banks = []
    for data in (npz, root):
        train, val, info = load_windows([str(data)], decoder.horizon, cfg, progress=False)
        assert len(train) > 0 and len(val) > 0
        bank, history = train_encoder(train, val, decoder, cfg, progress=False)
        banks.append((bank.state_dict(), history, train))
    (a, ha, wa), (b, hb, wb) = banks
    assert torch.equal(wa.obs, wb.obs) and torch.equal(wa.actions, wb.actions) and torch.equal(wa.speed, wb.speed)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert [h["train_mse"] for h in ha] == [h["train_mse"] for h in hb]
    # and through the CLI
    r = run_cli("experts", "train", "--data", str(root), "--out", str(tmp_path / "enc.safetensors"), "--train.epochs", "1",
                "--train.hidden", "16", "--train.oracle_steps", "5", "--train.oracle_starts", "1")
    assert r.returncode == 0, r.stderr[-3000:]
    assert (tmp_path / "enc.safetensors").is_file()


def test_efficient_imitate_reads_the_minari_copy(demos):
    from emts.training.efficient_imitate import dataset_demos

    npz, root = demos
    a, b = dataset_demos((str(npz),), "highway"), dataset_demos((str(root),), "highway")
    for k in ("obs", "actions", "end"):
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k))


def test_bad_datasets_and_folders_are_one_line_errors(demos, tmp_path, capsys):
    from emts.cli import main
    from emts.experts.minari_io import MinariDemos, export_minari

    npz, root = demos
    # exporting over an existing dataset, or into a folder that cannot be written
    with pytest.raises(UserError, match="already holds"):
        export_minari(npz, root, progress=False)
    assert export_minari(npz, root, progress=False, replace=True)["episodes"] == 3  # what a collect rerun does
    assert MinariDemos.open(root).seeds == [0, 1, 2] and [p.name for p in root.iterdir()] == ["emts"]
    blocker = tmp_path / "file.txt"
    blocker.write_text("x")
    assert main(["experts", "export", str(npz), "--out", str(blocker / "sub")]) != 0
    assert "cannot write" in one_line_error(capsys.readouterr().err)
    # a truncated HDF5 file
    bad = tmp_path / "bad"
    shutil.copytree(root, bad)
    h5 = bad / DATASET_ID / "data" / "main_data.hdf5"
    h5.write_bytes(h5.read_bytes()[:2000])
    assert main(["experts", "train", "--data", str(bad), "--out", str(tmp_path / "e.safetensors"), "--train.epochs", "1"]) != 0
    assert "corrupt" in one_line_error(capsys.readouterr().err)
    assert not (tmp_path / "e.safetensors").exists()
    # unreadable metadata, and a Minari dataset that emts did not write
    meta = bad / DATASET_ID / "data" / "metadata.json"
    good_meta = json.loads((root / DATASET_ID / "data" / "metadata.json").read_text())
    meta.write_text("{not json")
    with pytest.raises(UserError, match="corrupt"):
        MinariDemos.open(bad)
    shutil.copy2(root / DATASET_ID / "data" / "main_data.hdf5", h5)
    meta.write_text(json.dumps({k: v for k, v in good_meta.items() if k != "emts"}))
    with pytest.raises(UserError, match="not one emts wrote"):
        MinariDemos.open(bad)
    # an npz episode recorded before final observations were kept cannot become a Minari episode
    old = tmp_path / "old"
    shutil.copytree(npz, old, ignore=shutil.ignore_patterns("minari"))
    for f in (old / "episodes").glob("*.npz"):
        with np.load(f) as z:
            arrays = {k: z[k] for k in z.files if not k.startswith("final_")}
        np.savez_compressed(f, **arrays)
    with pytest.raises(UserError, match="final observation"):
        export_minari(old, tmp_path / "old_minari", progress=False)
    assert not (tmp_path / "old_minari" / DATASET_ID).exists()


def test_a_noise_injected_dataset_keeps_its_labels_in_the_minari_copy(tmp_path, monkeypatch):
    """DART data: the expert's own actions (the labels) travel with the Minari copy, apart from the
    executed, noisy ones, so an encoder trained from either copy imitates the same targets."""
    import minari

    from emts.experts.dataset import DemoDataset
    from emts.experts.demos import load_demonstrations

    out = tmp_path / "dart"
    r = run_cli("experts", "collect", "--expert", "expert-cruise", "--scenario", "highway", "--episodes", "1",
                "--out", str(out), "--env.time_limit", "30", "--action-noise", "0.2,0.05", "--format", "minari")
    assert r.returncode == 0, r.stderr[-3000:]
    src = DemoDataset.open(out)
    e = src.load(src.seeds[0])
    assert np.abs(e["actions"] - e["expert_actions"]).mean() > 0.01
    back = load_demonstrations(out / "minari").load(src.seeds[0])
    np.testing.assert_array_equal(back["expert_actions"], e["expert_actions"])
    np.testing.assert_array_equal(back["actions"], e["actions"])
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(out / "minari"))
    ds = minari.load_dataset("emts/highway-expert-cruise-v0")
    assert ds.storage.metadata["emts"]["action_noise"] == {"std": [0.2, 0.05], "corr": 0.9}
