"""Replay: round trip through .npz, FIFO eviction, incremental checkpoint chunks, sizes."""

from __future__ import annotations

import numpy as np
import pytest

from emts.errors import UserError
from emts.training.replay import ReplayBuffer, ReplaySpec, ReplayStore, Trajectory, load_trajectories

SPEC = ReplaySpec(obs_shape=(5, 84, 84), action_width=3, num_children=20, num_experts=3, latent_dim=3)
SPEC_SPEED = ReplaySpec(obs_shape=(5, 84, 84), action_width=3, num_children=20, num_experts=3, latent_dim=3, inputs=("speed",))


def test_speed_field_is_optional_and_old_specs_read_without_it():
    assert "speed" in SPEC_SPEED.fields and "speed" not in SPEC.fields
    assert ReplayBuffer(SPEC_SPEED, 4).bytes_per_decision() == ReplayBuffer(SPEC, 4).bytes_per_decision() + 4
    old = {k: v for k, v in SPEC.to_json().items() if k != "inputs"}  # a replay written before speed was stored
    assert ReplaySpec.from_json(old) == SPEC
    flagged = {**old, "speed": True, "progress": False}  # a replay that named its inputs with flags
    assert ReplaySpec.from_json(flagged) == SPEC_SPEED
    assert ReplaySpec.from_json(SPEC_SPEED.to_json()) == SPEC_SPEED


def random_traj(rng, n, terminal=True, boot=0.0, spec=SPEC) -> Trajectory:
    data = {}
    for name, (shape, dtype) in spec.fields.items():
        if dtype == np.uint8:
            data[name] = rng.integers(0, 256, (n, *shape), dtype=np.uint8)
        elif dtype == np.bool_:
            data[name] = rng.random((n, *shape)) < 0.8
        elif np.issubdtype(dtype, np.integer):
            data[name] = rng.integers(0, 50, (n, *shape)).astype(dtype)
        else:
            data[name] = rng.normal(size=(n, *shape)).astype(dtype)
    return Trajectory(data, terminal, boot)


def same(a: list, b: list, spec: ReplaySpec = SPEC) -> None:
    assert [i for i, _ in a] == [i for i, _ in b]
    for (_, ta), (_, tb) in zip(a, b):
        assert ta.terminal == tb.terminal and ta.bootstrap_value == pytest.approx(tb.bootstrap_value)
        for name in spec.fields:
            np.testing.assert_array_equal(ta.data[name], tb.data[name])
            assert ta.data[name].dtype == tb.data[name].dtype


@pytest.mark.parametrize("spec", [SPEC, SPEC_SPEED])
def test_round_trip_save_load_same_arrays(tmp_path, spec):
    rng = np.random.default_rng(0)
    buf = ReplayBuffer(spec, 200)
    for n, term in ((7, True), (12, False), (1, True)):
        buf.add(random_traj(rng, n, term, 3.5, spec=spec))
    buf.save(tmp_path / "replay.npz")
    loaded = ReplayBuffer.load(tmp_path / "replay.npz", capacity=200)
    assert loaded.spec == spec
    same(buf.trajectories(), loaded.trajectories(), spec)
    assert loaded.num_decisions == buf.num_decisions == 20
    for name in list(spec.fields) + ["traj_end", "traj_terminal", "traj_bootstrap", "live"]:
        np.testing.assert_array_equal(loaded.data[name][:20], buf.data[name][:20])
    # the file holds no pickled objects: numpy refuses object arrays with allow_pickle=False anyway
    with np.load(tmp_path / "replay.npz", allow_pickle=False) as z:
        assert all(z[k].dtype != object for k in z.files)


def test_fifo_eviction_keeps_whole_trajectories():
    rng = np.random.default_rng(1)
    buf = ReplayBuffer(SPEC, 10)
    for n in (4, 4, 4):  # the third wraps: the first is evicted
        buf.add(random_traj(rng, n))
    assert [tid for tid, _ in buf.trajectories()] == [1, 2]
    assert buf.num_decisions == 8 and buf.data["live"].sum() == 8
    buf.add(random_traj(rng, 3))  # written at 4-6, right after trajectory 2 (0-3): evicts trajectory 1 (4-7)
    assert [tid for tid, _ in buf.trajectories()] == [2, 3]
    assert buf.num_decisions == buf.data["live"].sum() == sum(t.length for _, t in buf.trajectories())
    pos = buf.sample_positions(1000, rng)
    assert buf.data["live"][pos].all()
    with pytest.raises(UserError):
        buf.add(random_traj(rng, 11))


def test_store_writes_only_new_trajectories_and_restores_exactly(tmp_path):
    rng = np.random.default_rng(2)
    buf = ReplayBuffer(SPEC, 30)
    store = ReplayStore(tmp_path)
    for _ in range(3):
        buf.add(random_traj(rng, 5))
    m1 = store.sync(buf)
    assert len(m1["chunks"]) == 1
    for _ in range(4):  # 35 decisions through a 30-decision buffer: eviction
        buf.add(random_traj(rng, 5))
    m2 = store.sync(buf)
    assert len(m2["chunks"]) == 2 and m2["chunks"][1]["first_id"] == 3  # only the new ones were written
    restored = ReplayStore(tmp_path).restore(m2)
    same(buf.trajectories(), restored.trajectories())
    assert restored.next_id == buf.next_id
    # a later sync of the restored store continues the chunk sequence
    restored.add(random_traj(rng, 2))
    store2 = ReplayStore(tmp_path)
    store2.restore(m2)
    m3 = store2.sync(restored)
    assert m3["chunks"][-1]["first_id"] == 7


def test_bytes_per_decision_and_corrupt_file(tmp_path):
    buf = ReplayBuffer(SPEC, 4)
    # obs 35280 + action 12 + reward 4 + value 4 + children 240 + visits 80 + valid 20 + steps 2
    # + log_p_me 80 + expert latents 36 + index 14 (end 8, terminal 1, bootstrap 4, live 1)
    assert buf.bytes_per_decision() == 35280 + 12 + 4 + 4 + 240 + 80 + 20 + 2 + 80 + 36 + 14
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(UserError, match="corrupt"):
        load_trajectories(bad)


def test_observation_inputs_travel_through_the_replay_only_when_the_network_reads_them():
    from emts import observation as ob
    from emts.networks.muzero import NetworkConfig

    info = {"speed_mps": 4.5, "time_left": 0.25, "route_completion": 0.6}
    o = ob.from_env(np.full((5, 84, 84), 7, np.uint8), info)
    np.testing.assert_allclose(o.progress, [0.25, 0.4])
    inputs = ob.stored_inputs(NetworkConfig(speed_input=True))
    assert inputs == ("speed",)
    spec = ReplaySpec(obs_shape=(5, 84, 84), action_width=3, num_children=20, inputs=inputs)
    rec = ob.to_replay(o, spec.inputs)
    assert set(rec) == {"obs", "speed"}
    data = {k: np.stack([v, v]) for k, v in rec.items()}
    back = ob.from_replay(data, np.array([1]))
    assert back.image.shape == (1, 5, 84, 84) and back.speed[0] == np.float32(4.5) and back.progress is None
    batch = ob.stack([o, o])
    assert batch.image.shape == (2, 5, 84, 84) and batch.progress.shape == (2, 2)
    assert ob.concat([batch, back]).progress is None and ob.concat([batch, batch]).speed.shape == (4,)


def test_episode_tally_counts_steps_return_speed_and_standing_decisions():
    from emts.episode import EpisodeTally

    t = EpisodeTally.start(5, {"speed_mps": 0.0, "task": "lane", "route_length_m": 80.0})
    for reward, kmh, n in ((1.0, 0.0, 10), (2.0, 1.0, 10), (-1.0, 30.0, 5)):
        t.decide()
        t.add(reward, {"speed_kmh": kmh}, n)
    r = t.result({"success": True, "route_completion": 1.0, "task": "lane"})
    assert (r.seed, r.task, r.steps, r.decisions, r.episode_return) == (5, "lane", 25, 3, 2.0)
    assert r.stopped_decisions == 2  # decisions 2 and 3 started below 2 km/h; the first never counts
    assert r.mean_speed_kmh == (0 * 10 + 1 * 10 + 30 * 5) / 25 and r.success and not r.worker_failure
    assert r.route_length_m == 80.0


def test_search_snapshot_restores_rewritten_search_fields_of_live_trajectories_only():
    """Reanalysis rewrites the search fields in memory; a checkpoint keeps them as a snapshot that
    is written back over the same trajectories (matched by id and length) of a rebuilt buffer."""
    rng = np.random.default_rng(3)
    trajs = [random_traj(rng, n) for n in (5, 7, 4)]
    buf = ReplayBuffer(SPEC, 16)  # 5 + 7 + 4 = 16 decisions: all live
    for t in trajs:
        buf.add(t)
    assert set(buf.search_fields()) == {"root_value", "children", "visits", "valid", "log_p_me", "expert_latents"}
    buf.data["visits"][:] += 100  # what a reanalysis does to every live decision
    buf.data["root_value"][:] = 7.0
    snap = buf.search_snapshot()
    assert list(snap["traj_ids"]) == [0, 1, 2] and list(snap["traj_lengths"]) == [5, 7, 4]
    assert snap["visits"].shape == (16, 20)

    rebuilt = ReplayBuffer(SPEC, 16)
    for t in trajs:
        rebuilt.add(t)  # the stored originals, as the replay chunks hold them
    assert rebuilt.data["root_value"].max() < 7.0
    snap["traj_lengths"][2] = 3  # a trajectory whose length no longer matches is left as stored
    snap = {k: (v[:15] if k not in ("traj_ids", "traj_lengths") else v) for k, v in snap.items()}
    assert rebuilt.apply_search_snapshot(snap) == 12
    np.testing.assert_array_equal(rebuilt.data["visits"][:12], buf.data["visits"][:12])
    assert (rebuilt.data["root_value"][:12] == 7.0).all() and (rebuilt.data["root_value"][12:] < 7.0).all()
    np.testing.assert_array_equal(rebuilt.data["obs"], buf.data["obs"])  # observations are never touched
