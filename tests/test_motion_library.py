"""Motion-primitive library: families, consistency of actions and states, semantics, I/O."""

import time

import numpy as np
import pytest

from emts.errors import UserError
from emts.motion.bicycle import initial_state, rollout_np
from emts.motion.library import FAMILIES, FAMILY_INDEX, LibraryConfig, build_library, load_library, save_library


@pytest.fixture(scope="module")
def small_lib():
    t = time.time()
    lib = build_library(LibraryConfig(density=0.12, solver_iters=60))
    lib.meta["test_build_s"] = time.time() - t
    return lib


def test_all_families_present_and_counts(small_lib):
    counts = small_lib.counts()
    assert set(counts) == set(FAMILIES)
    assert all(n > 0 for n in counts.values()), counts
    assert sum(counts.values()) == len(small_lib)
    assert small_lib.meta["test_build_s"] < 30


def test_actions_and_states_are_consistent(small_lib):
    lib = small_lib
    assert lib.actions.shape == (len(lib), 10, 2) and lib.states.shape == (len(lib), 10, 4)
    assert np.abs(lib.actions).max() <= 1.0
    re = rollout_np(initial_state(lib.v0.astype(np.float64)), lib.actions.astype(np.float64), lib.params)
    np.testing.assert_allclose(re, lib.states, atol=2e-3)
    assert (lib.states[..., 3] >= 0).all()
    assert lib.v0.min() >= 0 and lib.v0.max() <= 23.0 + 1.0


def test_family_semantics(small_lib):
    lib = small_lib
    s, v0 = lib.states, lib.v0

    def fam(name):
        return lib.family == FAMILY_INDEX[name]

    assert (s[fam("accelerate"), -1, 3] > v0[fam("accelerate")]).all()
    assert (s[fam("brake"), -1, 3] < v0[fam("brake")]).all()
    assert (s[fam("stop"), -1, 3] < 0.05).all()
    cr = fam("cruise")
    assert np.abs(s[cr, -1, 3] - v0[cr]).max() < 0.5 and np.abs(s[cr, :, 1]).max() < 1e-6
    for side, sign in (("left", 1), ("right", -1)):
        # turns rotate to their side; lateral families mostly end on their side (a window late in
        # a lane change curves back, in the start frame, to align with the road)
        turn = fam(f"turn_{side}")
        moved = s[:, -1, 0] > 1.0
        assert (sign * s[turn & moved, -1, 2] > 0).all() and (sign * s[turn, -1, 2] >= -1e-3).all()
        for f in (f"lane_change_{side}", f"probe_{side}"):
            assert sign * np.median(s[fam(f), -1, 1]) > 0.05, f
    # U-turn segments are the sharpest turns: heading change per metre travelled
    dist = np.linalg.norm(np.diff(np.concatenate([np.zeros((len(lib), 1, 2)), s[..., :2]], 1), axis=2), axis=-1).sum(-1)
    curv = np.abs(s[:, -1, 2]) / np.maximum(dist, 1e-6)
    assert np.median(curv[fam("uturn")]) > 3 * np.median(curv[fam("turn_left") | fam("turn_right")])


def test_lane_changes_reach_lane_width_over_several_windows():
    """Chaining the windows of one lane change is not possible here, but a whole 2 s lane change
    at T=20 must end about one width to the side, with the heading back to ~0."""
    lib = build_library(LibraryConfig(T=20, density=0.05, solver_iters=80))
    m = lib.family == FAMILY_INDEX["lane_change_left"]
    ends = lib.states[m, -1]
    full = (np.abs(ends[:, 2]) < 0.03) & (ends[:, 1] > 2.5)
    assert full.any() and ends[full, 1].max() <= 4.2


def test_save_load_round_trip_and_errors(small_lib, tmp_path):
    path = save_library(small_lib, tmp_path / "lib.npz")
    lib = load_library(path)
    np.testing.assert_array_equal(lib.actions, small_lib.actions)
    np.testing.assert_array_equal(lib.family, small_lib.family)
    assert lib.family_names == FAMILIES and lib.params == small_lib.params
    tr, te = lib.split(0.2, seed=3)
    assert len(tr) + len(te) == len(lib) and abs(len(te) - 0.2 * len(lib)) <= 1
    with pytest.raises(UserError, match="not found"):
        load_library(tmp_path / "missing.npz")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip file")
    with pytest.raises(UserError, match="corrupt"):
        load_library(bad)


def test_build_is_deterministic():
    a = build_library(LibraryConfig(density=0.05, solver_iters=5, seed=4))
    b = build_library(LibraryConfig(density=0.05, solver_iters=5, seed=4))
    np.testing.assert_array_equal(a.states, b.states)
    c = build_library(LibraryConfig(density=0.05, solver_iters=5, seed=5))
    assert len(c) != len(a) or not np.array_equal(c.v0, a.v0)
