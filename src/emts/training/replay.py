"""Replay of decision-level trajectories (one decision = one skill of T steps, or one step).

A :class:`Trajectory` is one episode (or the part of one that ended by a worker failure):
per decision the observation *before* it (the image, uint8, and the inputs the network reads:
:mod:`emts.observation`), the chosen tree action, the summed reward,
the search's root value, the K root children with their visit counts and validity, the log
fused expert density at the children (EMTS posterior target), the expert latents (optional
auxiliary loss) and the env steps it took; per trajectory whether it ended in a terminal
state and, if not, the value to bootstrap from after its last decision.

:class:`ReplayBuffer` keeps up to ``capacity`` decisions in flat preallocated arrays (so
targets are computed with vectorised gathers), evicting whole trajectories first-in first-out.
It saves to / loads from ``.npz`` (no pickle, written atomically). For checkpoints,
:class:`ReplayStore` writes only the trajectories added since the previous checkpoint as a
new chunk file, so a checkpoint never rewrites the whole buffer.
"""

from __future__ import annotations

import json
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from emts import observation
from emts.errors import UserError
from emts.utils.io import atomic_path

FORMAT_VERSION = 1


@dataclass(frozen=True)
class ReplaySpec:
    """Shapes of one stored decision."""

    obs_shape: tuple[int, ...]  # (C, H, W)
    action_width: int  # A
    num_children: int  # K
    num_experts: int = 0  # N (0 = no expert fields)
    latent_dim: int = 0  # d
    inputs: tuple[str, ...] = ()  # optional observation inputs stored (emts.observation.INPUTS: those the network reads)
    improved_policy: bool = False  # store the Gumbel root's improved policy [K] (search.root_selection gumbel)

    @property
    def fields(self) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
        k, a = self.num_children, self.action_width
        f = {
            **observation.replay_fields(self.obs_shape, self.inputs),
            "action": ((a,), np.dtype(np.float32)),
            "reward": ((), np.dtype(np.float32)),
            "root_value": ((), np.dtype(np.float32)),
            "children": ((k, a), np.dtype(np.float32)),
            "visits": ((k,), np.dtype(np.int32)),
            "valid": ((k,), np.dtype(np.bool_)),
            "steps": ((), np.dtype(np.int16)),
        }
        if self.improved_policy:
            f["improved_policy"] = ((k,), np.dtype(np.float32))
        if self.num_experts:
            f["log_p_me"] = ((k,), np.dtype(np.float32))
            f["expert_latents"] = ((self.num_experts, self.latent_dim), np.dtype(np.float32))
        return f

    def to_json(self) -> dict:
        return {"obs_shape": list(self.obs_shape), "action_width": self.action_width, "num_children": self.num_children,
                "num_experts": self.num_experts, "latent_dim": self.latent_dim, "inputs": list(self.inputs),
                "improved_policy": self.improved_policy}

    @classmethod
    def from_json(cls, d: dict) -> "ReplaySpec":
        # replays written before ``inputs`` name each stored input with a flag
        inputs = d["inputs"] if "inputs" in d else [n for n in observation.INPUTS if d.get(n, False)]
        return cls(tuple(d["obs_shape"]), int(d["action_width"]), int(d["num_children"]), int(d["num_experts"]),
                   int(d["latent_dim"]), tuple(inputs), bool(d.get("improved_policy", False)))


class Trajectory(NamedTuple):
    """L decisions of one episode. ``data[name]`` is ``[L, *shape]`` for every spec field."""

    data: dict[str, np.ndarray]
    terminal: bool  # ended in a terminal state (value 0 after it)
    bootstrap_value: float  # value after the last decision when not terminal

    @property
    def length(self) -> int:
        return int(self.data["reward"].shape[0])


# what a decision's root search produced: reanalysis (targets.reanalyse_fraction) rewrites these in place
SEARCH_FIELDS = ("root_value", "children", "visits", "valid", "improved_policy", "log_p_me", "expert_latents")

# per-decision bookkeeping next to the data fields
_INDEX_FIELDS = {"traj_end": np.dtype(np.int64), "traj_terminal": np.dtype(np.bool_),
                 "traj_bootstrap": np.dtype(np.float32), "live": np.dtype(np.bool_)}


class ReplayBuffer:
    """FIFO buffer of whole trajectories in flat arrays of ``capacity`` decisions."""

    def __init__(self, spec: ReplaySpec, capacity: int):
        self.spec = spec
        self.capacity = int(capacity)
        self.data = {n: np.zeros((self.capacity, *shape), dtype) for n, (shape, dtype) in spec.fields.items()}
        for n, dtype in _INDEX_FIELDS.items():
            self.data[n] = np.zeros(self.capacity, dtype)
        self._trajs: deque[tuple[int, int, int]] = deque()  # (traj_id, start, length), oldest first
        self._write = 0
        self.next_id = 0
        self.num_decisions = 0
        self.added_decisions = 0  # ever added (including evicted)

    # -- sizes ---------------------------------------------------------------------------
    @property
    def num_trajectories(self) -> int:
        return len(self._trajs)

    @property
    def oldest_id(self) -> int:
        return self._trajs[0][0] if self._trajs else self.next_id

    def bytes_per_decision(self) -> int:
        """Memory of one stored decision: data fields plus the per-decision index."""
        return int(sum(a.itemsize * int(np.prod(a.shape[1:])) for a in self.data.values()))

    # -- writing -------------------------------------------------------------------------
    def _evict_overlapping(self, start: int, stop: int) -> None:
        while self._trajs:
            tid, s, ln = self._trajs[0]
            if s < stop and s + ln > start:
                self._trajs.popleft()
                self.data["live"][s:s + ln] = False
                self.num_decisions -= ln
            else:
                break

    def add(self, traj: Trajectory, traj_id: int | None = None) -> None:
        n = traj.length
        if n == 0:
            return
        if n > self.capacity:
            raise UserError(f"a trajectory of {n} decisions does not fit a replay of {self.capacity}; "
                            "raise --replay.capacity_decisions")
        for name, (shape, _) in self.spec.fields.items():
            if name not in traj.data or traj.data[name].shape != (n, *shape):
                got = None if name not in traj.data else traj.data[name].shape
                raise ValueError(f"trajectory field {name!r} has shape {got}, expected {(n, *shape)}")
        if self._write + n > self.capacity:
            # the tail is too short: evict whatever still lives there, then wrap to the start
            self._evict_tail()
            self._write = 0
        start = self._write
        # FIFO: the oldest trajectories sit right after the write position
        self._evict_overlapping(start, start + n)
        for name in self.spec.fields:
            self.data[name][start:start + n] = traj.data[name]
        self.data["traj_end"][start:start + n] = start + n
        self.data["traj_terminal"][start:start + n] = bool(traj.terminal)
        self.data["traj_bootstrap"][start:start + n] = 0.0 if traj.terminal else float(traj.bootstrap_value)
        self.data["live"][start:start + n] = True
        tid = self.next_id if traj_id is None else int(traj_id)
        self._trajs.append((tid, start, n))
        self.next_id = tid + 1
        self._write = start + n
        self.num_decisions += n
        self.added_decisions += n

    def _evict_tail(self) -> None:
        self._evict_overlapping(self._write, self.capacity)

    # -- reading -------------------------------------------------------------------------
    def sample_positions(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """n flat indices of live decisions, uniformly with replacement."""
        live = np.flatnonzero(self.data["live"])
        if len(live) == 0:
            raise ValueError("sampling from an empty replay buffer")
        return live[rng.integers(0, len(live), size=n)]

    def trajectories(self, min_id: int = 0) -> list[tuple[int, Trajectory]]:
        """Live trajectories with id >= min_id, oldest first, as (id, Trajectory) copies."""
        out = []
        for tid, s, ln in self._trajs:
            if tid < min_id:
                continue
            data = {name: self.data[name][s:s + ln].copy() for name in self.spec.fields}
            out.append((tid, Trajectory(data, bool(self.data["traj_terminal"][s]), float(self.data["traj_bootstrap"][s]))))
        return out

    # -- search statistics (reanalysis) ---------------------------------------------------
    def search_fields(self) -> tuple[str, ...]:
        return tuple(n for n in SEARCH_FIELDS if n in self.spec.fields)

    def search_snapshot(self) -> dict[str, np.ndarray]:
        """The search fields of every live decision (trajectories oldest first) with their ids and
        lengths: what a checkpoint keeps of reanalysis, since replay chunks are written once."""
        spans = list(self._trajs)
        idx = np.concatenate([np.arange(s, s + ln) for _, s, ln in spans]) if spans else np.zeros(0, np.int64)
        out = {name: self.data[name][idx] for name in self.search_fields()}
        out["traj_ids"] = np.array([t for t, _, _ in spans], np.int64)
        out["traj_lengths"] = np.array([ln for _, _, ln in spans], np.int64)
        return out

    def apply_search_snapshot(self, snap: dict[str, np.ndarray]) -> int:
        """Write a :meth:`search_snapshot` back over the live trajectories it names (matched by id
        and length; others are left as stored). Returns the decisions restored."""
        offsets = np.concatenate([[0], np.cumsum(snap["traj_lengths"])])
        where = {int(t): (int(offsets[i]), int(ln)) for i, (t, ln) in enumerate(zip(snap["traj_ids"], snap["traj_lengths"]))}
        restored = 0
        for tid, s, ln in self._trajs:
            hit = where.get(tid)
            if hit is None or hit[1] != ln:
                continue
            for name in self.search_fields():
                if name in snap:
                    self.data[name][s:s + ln] = snap[name][hit[0]:hit[0] + ln]
            restored += ln
        return restored

    # -- files ---------------------------------------------------------------------------
    def save(self, path: str | Path) -> None:
        """Every live trajectory in one ``.npz`` (atomic)."""
        save_trajectories(path, self.spec, self.trajectories())

    @classmethod
    def load(cls, path: str | Path, capacity: int | None = None) -> "ReplayBuffer":
        spec, items = load_trajectories(path)
        total = sum(t.length for _, t in items)
        buf = cls(spec, capacity or max(total, 1))
        if items:
            buf.next_id = items[0][0]
        for tid, t in items:
            buf.add(t, traj_id=tid)
        return buf


def save_trajectories(path: str | Path, spec: ReplaySpec, items: list[tuple[int, Trajectory]]) -> None:
    """Trajectories as one ``.npz``: concatenated fields + per-trajectory ids, lengths, ends."""
    arrays: dict[str, np.ndarray] = {}
    for name, (shape, dtype) in spec.fields.items():
        parts = [t.data[name] for _, t in items]
        arrays["f_" + name] = np.concatenate(parts) if parts else np.zeros((0, *shape), dtype)
    arrays["traj_ids"] = np.array([tid for tid, _ in items], np.int64)
    arrays["traj_lengths"] = np.array([t.length for _, t in items], np.int64)
    arrays["traj_terminal"] = np.array([t.terminal for _, t in items], np.bool_)
    arrays["traj_bootstrap"] = np.array([t.bootstrap_value for _, t in items], np.float32)
    meta = {"format_version": FORMAT_VERSION, "spec": spec.to_json()}
    arrays["meta_json"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    with atomic_path(path, suffix=".tmp.npz") as tmp:
        np.savez(tmp, **arrays)


def load_trajectories(path: str | Path) -> tuple[ReplaySpec, list[tuple[int, Trajectory]]]:
    p = Path(path)
    if not p.is_file():
        raise UserError(f"replay file not found: {p}")
    try:
        with np.load(p, allow_pickle=False) as z:
            meta = json.loads(bytes(z["meta_json"]).decode())
            if meta.get("format_version") != FORMAT_VERSION:
                raise UserError(f"replay file {p} has format {meta.get('format_version')!r}, expected {FORMAT_VERSION}")
            spec = ReplaySpec.from_json(meta["spec"])
            fields = {name: z["f_" + name] for name in spec.fields}
            ids, lengths = z["traj_ids"], z["traj_lengths"]
            terminal, boot = z["traj_terminal"], z["traj_bootstrap"]
    except UserError:
        raise
    except Exception as exc:
        raise UserError(f"replay file {p} is corrupt ({type(exc).__name__}); resume from an earlier checkpoint") from None
    items, offset = [], 0
    for tid, ln, term, b in zip(ids, lengths, terminal, boot):
        data = {name: arr[offset:offset + ln] for name, arr in fields.items()}
        items.append((int(tid), Trajectory(data, bool(term), float(b))))
        offset += int(ln)
    return spec, items


class ReplayStore:
    """Incremental on-disk copy of a ReplayBuffer: one chunk file per checkpoint.

    ``sync(buffer)`` writes the trajectories added since the last sync (ids >= the last
    synced id) to a new chunk and returns the manifest (chunk files still holding a live
    trajectory). ``restore(manifest, capacity)`` rebuilds the buffer by re-adding the chunks
    in order, keeping the trajectories that were live at sync time (ids >= ``oldest_id``; they
    fit the capacity laid out from the start). Chunks not in
    the newest manifest are deleted by ``prune``.
    """

    def __init__(self, directory: str | Path):
        self.dir = Path(directory)
        self.chunks: list[dict] = []  # [{"file", "first_id", "end_id"}]
        self.synced_id = 0

    def sync(self, buf: ReplayBuffer) -> dict:
        new = buf.trajectories(min_id=self.synced_id)
        if new:
            first, end = new[0][0], new[-1][0] + 1
            name = f"chunk_{first:09d}_{end:09d}.npz"
            save_trajectories(self.dir / name, buf.spec, new)
            self.chunks.append({"file": name, "first_id": first, "end_id": end})
            self.synced_id = end
        oldest = buf.oldest_id
        self.chunks = [c for c in self.chunks if c["end_id"] > oldest]
        return {"chunks": list(self.chunks), "synced_id": self.synced_id, "next_id": buf.next_id,
                "oldest_id": oldest, "spec": buf.spec.to_json(), "capacity": buf.capacity}

    def prune(self) -> None:
        keep = {c["file"] for c in self.chunks}
        if self.dir.is_dir():
            for f in self.dir.glob("chunk_*.npz"):
                if f.name not in keep:
                    f.unlink(missing_ok=True)

    def restore(self, manifest: dict, capacity: int | None = None) -> ReplayBuffer:
        spec = ReplaySpec.from_json(manifest["spec"])
        buf = ReplayBuffer(spec, capacity or int(manifest["capacity"]))
        self.chunks = list(manifest["chunks"])
        for c in self.chunks:
            chunk_spec, items = load_trajectories(self.dir / c["file"])
            if chunk_spec != spec:
                raise UserError(f"replay chunk {c['file']} was written for another configuration")
            for tid, t in items:
                if tid >= int(manifest["oldest_id"]):
                    buf.add(t, traj_id=tid)
        buf.next_id = int(manifest["next_id"])
        self.synced_id = int(manifest["synced_id"])
        return buf
