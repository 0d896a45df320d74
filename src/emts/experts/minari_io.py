"""Expert demonstrations as Minari datasets (Farama's offline-RL format), next to emts's npz.

``export_minari(NPZ_DIR, ROOT)`` writes one Minari dataset (HDF5, lossless: no JPEG) under a
Minari datasets root, with id ``emts/<scenario>-<expert>-v0``::

    ROOT/emts/<scenario>-<expert>-v0/data/{metadata.json, main_data.hdf5}

Minari's own loader reads it (``MINARI_DATASETS_PATH=ROOT``, ``minari.load_dataset(id)``, or
``minari.MinariDataset(ROOT/<id>/data)``); emts's readers (``emts experts train --data``,
EfficientImitate's ``imitation.data``) take ROOT, the dataset folder or its ``data`` folder.
Episode ``i`` of L steps, in Minari's conventions:

=========================  =====================  =================================================
field                      dtype, shape           meaning
=========================  =====================  =================================================
``observations``           uint8 [L+1, 5, 84, 84]  the npz ``obs`` and the observation after the last step
``actions``                float32 [L, 2]         ``[throttle, steer]`` executed
``rewards``                float32 [L]
``terminations``           bool [L]               True at the last step unless the episode timed out
``truncations``            bool [L]               True at the last step when it timed out
``infos["expert"]``        str [L+1]              the demonstrator
``infos["best_fit_latent"]`` float32 [L+1, d]     the latent whose decoded skill best fits
                                                  ``actions[i:i+T]`` (gradient descent through the
                                                  frozen skill decoder, as ``oracle_mse``); NaN where
                                                  ``i + T > L``
``infos["speed_mps"]``,    float32 [L+1]          the ego when ``observations[i]`` was seen
``infos["heading_rad"]``
``infos["front_dist_m"]``, float32 / int16 / str  after the step that led to ``observations[i]``
``infos["lane_index"]``,   [L+1]                  (entry 0, reset's info: inf, -1, "")
``infos["road"]``
``infos["expert_control"]``  bool [L+1]           (mixed-control datasets) the expert drove action i
``infos["expert_actions"]``  float32 [L+1, 2]     (noise-injected datasets) the expert's own action i, the
                                                  label (``actions`` carry the noise); NaN at entry L
=========================  =====================  =================================================

Each episode's metadata (``seed`` and the npz outcome scalars: success, crash, route_completion,
...) is stored with it; the dataset's ``metadata.json`` holds an ``emts`` section (format, expert,
scenario, env config, skill decoder). ``MinariDemos`` reads such a dataset back into exactly the
episode dicts of :func:`emts.experts.dataset.read_episode`.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import warnings
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from emts.errors import UserError

FORMAT = "emts-expert-demos-minari"
FORMAT_VERSION = 1
NAMESPACE = "emts"
FINAL_KEYS = ("final_obs", "final_speed_mps", "final_heading_rad")


def dataset_id(scenario: str, expert: str) -> str:
    return f"{NAMESPACE}/{scenario}-{expert}-v0"


@contextmanager
def _datasets_root(root: Path) -> Iterator[None]:
    """Minari resolves dataset ids against MINARI_DATASETS_PATH: point it at ``root`` meanwhile."""
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = old


def _import_minari():
    try:
        import minari
    except ImportError:
        raise UserError("the Minari format needs the minari package: pip install 'minari[hdf5]==0.5.4'") from None
    return minari


# -- writing ----------------------------------------------------------------------------------
def best_fit_latents(episodes: list[dict[str, Any]], decoder, starts: int = 4, steps: int = 150,
                     seed: int = 0) -> list[np.ndarray]:
    """Per episode ``[L+1, d]`` float32: at step i the latent whose decoded skill best fits
    ``actions[i:i+T]`` (NaN without a full window). One batched fit over all episodes' windows."""
    import torch

    from emts.experts.encoder import Windows, oracle_latents

    T, d = int(decoder.horizon), int(decoder.latent_dim)
    outs = [np.full((int(ep["length"]) + 1, d), np.nan, np.float32) for ep in episodes]
    index = [(e, t) for e, ep in enumerate(episodes) for t in range(int(ep["length"]) - T + 1)]
    if not index:
        return outs
    acts = np.stack([episodes[e]["actions"][t:t + T] for e, t in index]).astype(np.float32)
    speeds = np.array([episodes[e]["speed_mps"][t] for e, t in index], np.float32)
    m = len(index)
    w = Windows(torch.zeros((m, 0)), torch.from_numpy(speeds), torch.from_numpy(acts), np.zeros(m, str),
                np.zeros(m, int), np.zeros(m, int))
    z, _ = oracle_latents(decoder, w, starts, steps, seed=seed)
    z = z.numpy().astype(np.float32)
    for (e, t), zi in zip(index, z):
        outs[e][t] = zi
    return outs


def episode_buffer(ep: dict[str, Any], index: int, latents: np.ndarray):
    """One npz episode dict (with its final observation) -> a Minari ``EpisodeBuffer``."""
    from minari.data_collector import EpisodeBuffer

    L = int(ep["length"])
    infos = {
        "expert": [str(ep["expert"])] * (L + 1),
        "best_fit_latent": latents,
        "speed_mps": np.append(ep["speed_mps"], np.float32(ep["final_speed_mps"])).astype(np.float32),
        "heading_rad": np.append(ep["heading_rad"], np.float32(ep["final_heading_rad"])).astype(np.float32),
        "front_dist_m": np.concatenate([[np.inf], ep["front_dist_m"]]).astype(np.float32),
        "lane_index": np.concatenate([[-1], ep["lane_index"]]).astype(np.int16),
        "road": [""] + [str(r) for r in ep["road"]],
    }
    if "expert_control" in ep:
        infos["expert_control"] = np.append(ep["expert_control"], False).astype(bool)
    if "expert_actions" in ep:
        infos["expert_actions"] = np.concatenate([ep["expert_actions"], np.full((1, 2), np.nan)]).astype(np.float32)
    timeout = bool(ep["timeout"])
    terminations = np.zeros(L, bool)
    truncations = np.zeros(L, bool)
    (truncations if timeout else terminations)[-1] = True
    return EpisodeBuffer(id=index, seed=int(ep["seed"]),
                         observations=np.concatenate([ep["obs"], np.asarray(ep["final_obs"])[None]]).astype(np.uint8),
                         actions=np.asarray(ep["actions"], np.float32), rewards=np.asarray(ep["rewards"], np.float32),
                         terminations=terminations, truncations=truncations, infos=infos)


def _episode_metadata(ep: dict[str, Any]) -> dict[str, Any]:
    from emts.experts.dataset import OUTCOME_KEYS

    return {f"emts_{k}": ep[k] for k in OUTCOME_KEYS}


def export_minari(src: str | Path, out: str | Path, dataset_name: str | None = None, decoder_path: str | None = None,
                  progress: bool = True, replace: bool = False) -> dict[str, Any]:
    """Write the npz dataset ``src`` as a Minari dataset under the datasets root ``out``; returns a summary.

    Written into a hidden folder of ``out`` and moved into place at the end: an interrupted
    export leaves no half-written dataset behind. ``replace``: an existing copy of the same id is
    replaced (``collect --format minari`` rerun on a grown dataset), otherwise it is an error."""
    from tqdm import tqdm

    from emts.experts.dataset import DemoDataset
    from emts.experts.encoder import decoder_sha, resolve_decoder

    minari = _import_minari()
    ds = DemoDataset.open(src)
    if not len(ds):
        raise UserError(f"{src} holds no episodes yet; run `emts experts collect` first")
    did = dataset_name or dataset_id(ds.scenario, ds.expert)
    out = Path(out)
    target = out / did
    if target.exists() and not replace:
        raise UserError(f"{target} already holds a Minari dataset; delete it or choose another --out")
    try:
        out.mkdir(parents=True, exist_ok=True)
        tmp_root = Path(tempfile.mkdtemp(prefix=".minari-export-", dir=out))
    except OSError as exc:
        raise UserError(f"cannot write to {out}: {exc.strerror or type(exc).__name__}; choose a writable folder") from None
    decoder = resolve_decoder(decoder_path)
    import dataclasses

    import gymnasium as gym

    env_spec = dataclasses.replace(gym.spec(f"emts/{ds.scenario}-v0"), kwargs=dict(ds.manifest["env_config"]))
    steps = 0
    try:
        with _datasets_root(tmp_root):
            # best-fit latents first, from the actions alone (no images), in one batched fit
            latents = best_fit_latents([ds.load(seed, arrays=False) for seed in ds.seeds], decoder)
            dataset = None
            bar = tqdm(ds.seeds, desc=f"minari {did}", unit="ep", disable=not progress, dynamic_ncols=True)
            for i, seed in enumerate(bar):
                ep = ds.load(seed)
                missing = [k for k in FINAL_KEYS if k not in ep]
                if missing:
                    raise UserError(f"episode {seed} of {src} was recorded without its final observation; re-collect "
                                    "the dataset with this emts into a new --out to export it to Minari")
                buf = episode_buffer(ep, i, latents[i])
                if dataset is None:
                    with warnings.catch_warnings():  # no code permalink / author e-mail to give: not a user concern
                        warnings.simplefilter("ignore", UserWarning)
                        dataset = minari.create_dataset_from_buffers(
                            did, [buf], env=env_spec, eval_env=env_spec, algorithm_name=ds.expert, author={"emts"},
                            description=f"emts expert demonstrations: {ds.expert} on {ds.scenario} (MetaDrive), "
                                        "one episode per training seed; infos carry the best-fit skill latent",
                            data_format="hdf5", jpeg_encoding=False, requirements=["emts", "metadrive-simulator==0.4.3"])
                else:
                    dataset.update_dataset_from_buffer([buf])
                dataset.storage.update_episode_metadata([_episode_metadata(ep)], [i])
                steps += int(ep["length"])
            bar.close()
            dataset.storage.update_metadata({"emts": {
                "format": FORMAT, "format_version": FORMAT_VERSION, "expert": ds.expert, "scenario": ds.scenario,
                "env_config": ds.manifest["env_config"], "seed_start": ds.manifest.get("seed_start"),
                "mixed_control": ds.manifest.get("mixed_control"),
                "action_noise": ds.manifest.get("action_noise"), "source": str(Path(src)),
                "decoder_sha": decoder_sha(decoder), "horizon": int(decoder.horizon)}})
        target.parent.mkdir(parents=True, exist_ok=True)
        ns_meta = tmp_root / NAMESPACE / "namespace_metadata.json"
        if ns_meta.is_file() and not (out / NAMESPACE / ns_meta.name).exists():
            shutil.copy2(ns_meta, out / NAMESPACE / ns_meta.name)
        if target.exists():  # replace: swap the old copy out only once the new one is complete
            os.replace(target, tmp_root / "previous")
        os.replace(tmp_root / did, target)
    except OSError as exc:
        raise UserError(f"cannot write the Minari dataset to {out}: {exc.strerror or type(exc).__name__}") from None
    finally:
        shutil.rmtree(tmp_root, ignore_errors=True)
    return {"dataset_id": did, "root": str(out), "path": str(target), "episodes": len(ds), "steps": steps}


# -- reading ----------------------------------------------------------------------------------
def find_minari(path: str | Path) -> Path | None:
    """The ``data`` folder of the Minari dataset at ``path`` (a datasets root holding exactly one
    dataset, a dataset folder, or its data folder); None when there is none."""
    p = Path(path)
    if (p / "metadata.json").is_file() and (p / "main_data.hdf5").exists():
        return p
    if (p / "data" / "metadata.json").is_file():
        return p / "data"
    if not p.is_dir():
        return None
    found = sorted(m.parent for m in p.glob("**/data/metadata.json"))
    if len(found) > 1:
        raise UserError(f"{p} holds {len(found)} Minari datasets; pass one of them: "
                        f"{', '.join(str(f.parent) for f in found[:4])}")
    return found[0] if found else None


def _corrupt(path: Path, why: str) -> UserError:
    return UserError(f"Minari dataset {path} is corrupt or unreadable ({why}); re-export it with `emts experts export`")


class MinariDemos:
    """A Minari copy of an expert dataset, read like :class:`emts.experts.dataset.DemoDataset`."""

    def __init__(self, root: Path, dataset, meta: dict[str, Any], episode_meta: list[dict[str, Any]]):
        self.root = root
        self.dataset = dataset
        self.meta = meta
        self._episode_meta = episode_meta
        self._index = {int(m["seed"]): i for i, m in enumerate(episode_meta)}

    @classmethod
    def open(cls, path: str | Path) -> "MinariDemos":
        minari = _import_minari()
        data = find_minari(path)
        if data is None:
            raise UserError(f"{path} is not a Minari dataset (no data/metadata.json)")
        try:
            dataset = minari.MinariDataset(data)
            meta = dataset.storage.metadata.get("emts")
        except (OSError, ValueError, KeyError, TypeError, AssertionError) as exc:
            raise _corrupt(data, type(exc).__name__) from None
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            raise UserError(f"{data} is a Minari dataset but not one emts wrote (no 'emts' metadata); "
                            "emts reads datasets made by `emts experts export`")
        if meta.get("format_version") != FORMAT_VERSION:
            raise UserError(f"{data} has emts Minari format version {meta.get('format_version')}, this emts reads "
                            f"{FORMAT_VERSION}; re-export it")
        try:
            episode_meta = list(dataset.storage.get_episode_metadata(range(dataset.total_episodes)))
        except (OSError, ValueError, KeyError, TypeError, AssertionError) as exc:
            raise _corrupt(data, type(exc).__name__) from None
        if any("seed" not in m for m in episode_meta):
            raise _corrupt(data, "an episode has no seed")
        return cls(data.parent, dataset, meta, episode_meta)

    @property
    def manifest(self) -> dict[str, Any]:
        return {**self.meta, "episodes": self.episodes, "complete": True}

    @property
    def expert(self) -> str:
        return self.meta["expert"]

    @property
    def scenario(self) -> str:
        return self.meta["scenario"]

    @property
    def episodes(self) -> list[dict[str, Any]]:
        return [{k[len("emts_"):]: _scalar(v) for k, v in m.items() if k.startswith("emts_")} for m in self._episode_meta]

    @property
    def seeds(self) -> list[int]:
        return [int(m["seed"]) for m in self._episode_meta]

    def load(self, seed: int, arrays: bool = True) -> dict[str, Any]:
        """The episode of ``seed`` as :func:`emts.experts.dataset.read_episode` returns it (plus the final keys)."""
        if int(seed) not in self._index:
            raise UserError(f"Minari dataset {self.root} has no episode for seed {seed}")
        i = self._index[int(seed)]
        try:
            ep = self.dataset[i]
        except (OSError, ValueError, KeyError, TypeError, IndexError) as exc:
            raise _corrupt(self.root, type(exc).__name__) from None
        return episode_from_minari(ep, self._episode_meta[i], self.root, arrays)

    def __iter__(self) -> Iterator[dict[str, Any]]:
        for s in self.seeds:
            yield self.load(s)

    def __len__(self) -> int:
        return len(self._episode_meta)


def _scalar(v):
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.generic):
        return v.item()
    return v


def _strings(a) -> np.ndarray:
    return np.asarray([x.decode() if isinstance(x, bytes) else str(x) for x in np.asarray(a, dtype=object)], dtype=str)


def episode_from_minari(ep, meta: dict[str, Any], where: Path, arrays: bool = True) -> dict[str, Any]:
    """A Minari ``EpisodeData`` (written by :func:`export_minari`) -> the npz episode dict."""
    from emts.experts.dataset import ARRAY_KEYS, OUTCOME_KEYS

    try:
        L = int(len(ep.rewards))
        obs = np.asarray(ep.observations)
        inf = ep.infos or {}
        out: dict[str, Any] = {k: _scalar(meta[f"emts_{k}"]) for k in OUTCOME_KEYS}
        out.update({
            "actions": np.asarray(ep.actions, np.float32), "rewards": np.asarray(ep.rewards, np.float32),
            "speed_mps": np.asarray(inf["speed_mps"][:L], np.float32),
            "dones": np.asarray(ep.terminations, bool) | np.asarray(ep.truncations, bool),
            "front_dist_m": np.asarray(inf["front_dist_m"][1:], np.float32),
            "lane_index": np.asarray(inf["lane_index"][1:], np.int16), "road": _strings(inf["road"][1:]),
            "heading_rad": np.asarray(inf["heading_rad"][:L], np.float32),
            "final_speed_mps": np.float32(inf["speed_mps"][L]), "final_heading_rad": np.float32(inf["heading_rad"][L]),
            "best_fit_latent": np.asarray(inf["best_fit_latent"], np.float32),
        })
        if "expert_control" in inf:
            out["expert_control"] = np.asarray(inf["expert_control"][:L], bool)
        if "expert_actions" in inf:
            out["expert_actions"] = np.asarray(inf["expert_actions"][:L], np.float32)
        if arrays:
            out["obs"] = obs[:L].astype(np.uint8)
            out["final_obs"] = obs[L].astype(np.uint8)
    except (KeyError, IndexError, TypeError, ValueError) as exc:
        raise _corrupt(where, f"episode {ep.id}: {type(exc).__name__}") from None
    for k, (dtype, shape) in ARRAY_KEYS.items():
        if k == "obs" and not arrays:
            continue
        if out[k].shape != (L, *shape):
            raise _corrupt(where, f"episode {ep.id}: {k} has shape {out[k].shape}, expected {(L, *shape)}")
    if L < 1 or int(out["length"]) != L or not out["dones"][-1] or out["dones"][:-1].any() or obs.shape[0] != L + 1:
        raise _corrupt(where, f"episode {ep.id}: episode length or boundary flags are inconsistent")
    return out
