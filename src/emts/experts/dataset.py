"""Expert demonstration datasets: one compressed npz per episode plus a JSON manifest.

Layout of a dataset directory (format version :data:`FORMAT_VERSION`)::

    DIR/
      dataset.json            manifest: expert, scenario, env config, seed range, episode list
      episodes/<seed>.npz     one episode each, written atomically (temp file + rename)

An episode file (``numpy.savez_compressed``, read with ``allow_pickle=False``) holds, for an
episode of L decisions (one per 0.1 s step):

=====================  ==========================  =============================================
key                    dtype, shape                meaning
=====================  ==========================  =============================================
``obs``                uint8 [L, 5, 84, 84]        bird's-eye view *before* action t
``actions``            float32 [L, 2]              ``[throttle, steer]`` executed, clipped to [-1, 1]
``rewards``            float32 [L]                 reward of step t
``speed_mps``          float32 [L]                 ego speed when ``obs[t]`` was seen
``dones``              bool [L]                    True at the last step only
``front_dist_m``       float32 [L]                 distance to the vehicle ahead after step t (inf: none)
``lane_index``         int16 [L]                   lateral lane index after step t
``road``               str [L]                     road id after step t (lane changes = index changes on one road)
``heading_rad``        float32 [L]                 (optional) ego world heading when ``obs[t]`` was seen
``expert_control``     bool [L]                    (optional, mixed-control datasets) the expert drove step t
``expert_actions``     float32 [L, 2]              (optional, noise-injected datasets) the expert's own action at
                                                   step t, before the noise; the training label
``final_obs``, ...     uint8 [5, 84, 84], float32  (optional) observation, speed and heading after the last step
``seed`` ... scalars   0-d arrays                  see :data:`OUTCOME_KEYS`
=====================  ==========================  =============================================

The set of seeds of a dataset is fixed by ``seed_start`` and ``episodes`` (training seeds only,
``[0, env.train_seeds)``); collection skips seeds whose file exists and loads, re-records
missing or unreadable ones, and rebuilds the manifest from the files, so an interrupted
collection resumes without losing or duplicating episodes.

**Mixed control (DAgger).** With a ``learner`` (an intention encoder, ``--learner``), the learner
and the expert take turns: at each decision the learner is due, the expert takes over for
``takeover_steps`` steps with probability ``expert_share``, otherwise the learner executes one
skill (T steps, open loop, as EMTS acts). With ``intervene_below`` (``--intervene-below
THROTTLE``) the expert also takes over at once, mid-skill, whenever its own throttle falls below
that value while the learner's next action does not (the expert brakes where the learner would
drive on: HG-DAgger's gated intervention, Kelly et al. 2019), so that the data hold the states
where braking is due, which learner and expert rarely reach otherwise. ``expert_control`` marks
the expert's steps; only windows driven by the expert throughout are training windows
(:mod:`emts.experts.train`), so an encoder learns what its expert does *from the states the
encoder itself reaches*. The expert policy sees every step (its lane and timers stay in sync
while the learner drives).

**Noise injection (DART, Laskey et al. 2017).** With ``action_noise`` (``--action-noise
THROTTLE,STEER``) the expert drives every step, but each executed action carries Gaussian noise,
correlated over time (AR(1), ``noise_corr`` per 0.1 s step) so that small heading and speed
errors build up as an open-loop skill's do; ``expert_actions`` records what the expert asked for,
the label of every window. An encoder so learns how its expert *recovers* from the small errors it
will make itself, without an encoder in the loop.
"""

from __future__ import annotations

import json
import math
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from emts.errors import UserError

FORMAT = "emts-expert-demos"
FORMAT_VERSION = 1
MANIFEST = "dataset.json"
DEMO_ROOT = Path("runs/experts/data")  # where training looks for `emts experts collect` datasets by default
EPISODE_DIR = "episodes"
OUTCOME_KEYS = ("seed", "success", "crash", "out_of_road", "timeout", "route_completion", "length", "episode_return",
                "route_length_m", "distance_m", "time_limit", "task", "expert", "scenario")
OPTIONAL_ARRAY_KEYS = {"heading_rad": (np.float32, ()), "expert_control": (np.bool_, ()),
                       "expert_actions": (np.float32, (2,))}
# (optional, per episode) the state after the last step: Minari's observations include it (emts.experts.minari_io)
FINAL_KEYS = {"final_obs": (np.uint8, (5, 84, 84)), "final_speed_mps": (np.float32, ()), "final_heading_rad": (np.float32, ())}
ARRAY_KEYS = {"obs": (np.uint8, (5, 84, 84)), "actions": (np.float32, (2,)), "rewards": (np.float32, ()),
              "speed_mps": (np.float32, ()), "dones": (np.bool_, ()), "front_dist_m": (np.float32, ()),
              "lane_index": (np.int16, ()), "road": (None, ())}


def recorded_datasets(scenario: str, protocol: str) -> list[Path]:
    """The complete datasets of ``scenario`` under ``DEMO_ROOT/*/`` recorded under ``protocol``."""
    out = []
    for manifest in sorted(DEMO_ROOT.glob(f"*/{scenario}/{MANIFEST}")):
        try:
            meta = json.loads(manifest.read_text())
        except (OSError, ValueError):
            continue
        if meta.get("complete") and (meta.get("env_config") or {}).get("protocol", "strict") == protocol:
            out.append(manifest.parent)
    return out


def episode_path(root: str | Path, seed: int) -> Path:
    return Path(root) / EPISODE_DIR / f"{int(seed)}.npz"


# -- recording --------------------------------------------------------------------------------
class MixedControlDriver:
    """The expert and a learner taking turns (see "Mixed control" in the module docstring).

    ``expert_in_control`` says who produced the last action of :meth:`act`.
    """

    def __init__(self, expert, learner, expert_share: float, takeover_steps: int, intervene_below: float | None = None):
        self.expert, self.learner = expert, learner
        self.name = expert.name
        self.expert_share, self.takeover_steps = float(expert_share), int(takeover_steps)
        self.intervene_below = None if intervene_below is None else float(intervene_below)
        self.rng = np.random.default_rng(0)
        self.queue: list[np.ndarray] = []
        self.expert_left = 0
        self.expert_in_control = True

    def reset(self, env, seed: int) -> None:
        self.expert.reset(env, seed)
        self.learner.reset(env, seed)
        self.rng = np.random.default_rng([int(seed), 7])
        self.queue, self.expert_left = [], 0

    def act(self, obs, env) -> np.ndarray:
        a_expert = np.asarray(self.expert.act(obs, env), dtype=np.float64).reshape(2)  # every step: keeps its state
        if self.expert_left == 0 and not self.queue:
            if self.rng.random() < self.expert_share:
                self.expert_left = self.takeover_steps
            else:
                skill = np.asarray(self.learner.act(obs, env), dtype=np.float64)
                self.queue = list(skill.reshape(-1, 2))
        if self.queue and self.intervene_below is not None and a_expert[0] < self.intervene_below <= self.queue[0][0]:
            self.queue, self.expert_left = [], self.takeover_steps
        if self.expert_left > 0:
            self.expert_left -= 1
            self.expert_in_control = True
            return a_expert
        self.expert_in_control = False
        return self.queue.pop(0)


class NoisyExpertDriver:
    """The expert with AR(1) Gaussian noise on its executed actions (see "Noise injection" above).

    ``expert_action`` is the expert's own action of the last :meth:`act` (the label)."""

    def __init__(self, expert, noise_std: tuple[float, float], noise_corr: float):
        self.expert, self.name = expert, expert.name
        self.std = np.asarray(noise_std, np.float64).reshape(2)
        self.corr = float(noise_corr)
        self.rng = np.random.default_rng(0)
        self.noise = np.zeros(2)
        self.expert_action = np.zeros(2)

    def reset(self, env, seed: int) -> None:
        self.expert.reset(env, seed)
        self.rng = np.random.default_rng([int(seed), 11])
        self.noise = self.rng.normal(0.0, 1.0, 2) * self.std  # stationary from the first step

    def act(self, obs, env) -> np.ndarray:
        self.expert_action = np.clip(np.asarray(self.expert.act(obs, env), np.float64).reshape(2), -1.0, 1.0)
        a = self.expert_action + self.noise
        self.noise = self.corr * self.noise + np.sqrt(1.0 - self.corr ** 2) * self.rng.normal(0.0, 1.0, 2) * self.std
        return np.clip(a, -1.0, 1.0)


def record_episode(env, driver, seed: int) -> dict[str, Any]:
    """Drive one episode with ``driver``; returns the episode's arrays and outcome (see module doc)."""
    from emts.experts.metrics import measure_step

    obs, info = env.reset(seed=int(seed))
    driver.reset(env, int(seed))
    speed = float(info["speed_mps"])
    frames, actions, rewards, speeds, fronts, lanes, roads, headings = [], [], [], [], [], [], [], []
    control: list[bool] = []
    labels: list[np.ndarray] = []
    mixed, noisy = isinstance(driver, MixedControlDriver), isinstance(driver, NoisyExpertDriver)
    while True:
        a = np.clip(np.asarray(driver.act(obs, env), dtype=np.float64).reshape(2), -1.0, 1.0)
        if mixed:
            control.append(driver.expert_in_control)
        if noisy:
            labels.append(driver.expert_action)
        frames.append(obs)
        headings.append(float(env.vehicle.heading_theta))
        actions.append(a)
        speeds.append(speed)
        obs, r, term, trunc, info = env.step(a)
        f, lane_i, road = measure_step(env)
        rewards.append(r)
        fronts.append(f)
        lanes.append(lane_i)
        roads.append(road)
        speed = float(info["speed_mps"])
        if term or trunc:
            break
    n = len(actions)
    dones = np.zeros(n, bool)
    dones[-1] = True
    extra = {"expert_control": np.asarray(control, bool)} if mixed else {}
    if noisy:
        extra["expert_actions"] = np.asarray(labels, np.float32)
    return {
        **extra,
        "obs": np.stack(frames).astype(np.uint8),
        "actions": np.asarray(actions, np.float32),
        "rewards": np.asarray(rewards, np.float32),
        "speed_mps": np.asarray(speeds, np.float32),
        "dones": dones,
        "front_dist_m": np.asarray(fronts, np.float32),
        "lane_index": np.asarray(lanes, np.int16),
        "road": np.asarray(roads, dtype=str),
        "heading_rad": np.asarray(headings, np.float32),
        "final_obs": np.asarray(obs, np.uint8), "final_speed_mps": np.float32(speed),
        "final_heading_rad": np.float32(env.vehicle.heading_theta),
        "seed": int(seed), "success": bool(info["success"]), "crash": bool(info["crash"]),
        "out_of_road": bool(info["out_of_road"]), "timeout": bool(info["timeout"]),
        "route_completion": float(info["route_completion"]), "length": n, "episode_return": float(info["return"]),
        "route_length_m": float(env.route_length), "distance_m": float(env.vehicle.navigation.travelled_length),
        "time_limit": int(env.max_steps), "task": str(info["task"]), "expert": str(driver.name),
        "scenario": str(env.cfg.scenario),
    }


def write_episode(root: str | Path, ep: dict[str, Any]) -> Path:
    """Write one episode atomically to ``episodes/<seed>.npz``."""
    from emts.utils.io import atomic_path

    path = episode_path(root, ep["seed"])
    arrays = {k: np.asarray(ep[k]) for k in list(ARRAY_KEYS) + list(OUTCOME_KEYS)}
    arrays.update({k: np.asarray(ep[k]) for k in (*OPTIONAL_ARRAY_KEYS, *FINAL_KEYS) if k in ep})
    arrays["format_version"] = np.asarray(FORMAT_VERSION)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, **arrays)
    return path


# -- reading ----------------------------------------------------------------------------------
def _corrupt(path: Path, why: str) -> UserError:
    return UserError(f"dataset file {path} is corrupt or truncated ({why}); delete it and rerun "
                     "`emts experts collect` with the same arguments to re-record it")


def read_episode(path: str | Path, arrays: bool = True) -> dict[str, Any]:
    """Load and validate one episode file; a bad file raises UserError naming it.

    ``arrays=False`` reads the outcome scalars and the per-step metrics only (skips the images).
    """
    path = Path(path)
    if not path.is_file():
        raise UserError(f"dataset file {path} not found")
    try:
        with np.load(path, allow_pickle=False) as z:
            keys = set(z.files)
            missing = (set(ARRAY_KEYS) | set(OUTCOME_KEYS)) - keys
            if missing:
                raise _corrupt(path, f"missing {sorted(missing)}")
            version = int(z["format_version"]) if "format_version" in keys else -1
            if version != FORMAT_VERSION:
                raise UserError(f"dataset file {path} has format version {version}, this emts reads {FORMAT_VERSION}; re-collect it")
            out: dict[str, Any] = {}
            for k in OUTCOME_KEYS:
                v = z[k]
                out[k] = v.item() if v.dtype.kind != "U" else str(v)
            for k in ARRAY_KEYS:
                if k == "obs" and not arrays:
                    continue
                out[k] = z[k]
            for k in OPTIONAL_ARRAY_KEYS:
                if k in keys:
                    out[k] = z[k]
            for k in FINAL_KEYS:
                if k in keys and (arrays or k != "final_obs"):
                    out[k] = z[k]
    except UserError:
        raise
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError, zipfile.LargeZipFile) as exc:
        raise _corrupt(path, type(exc).__name__) from None
    except Exception as exc:  # zlib.error and friends
        raise _corrupt(path, type(exc).__name__) from None
    n = int(out["length"])
    for k, (dtype, shape) in {**ARRAY_KEYS, **OPTIONAL_ARRAY_KEYS}.items():
        if k not in out:
            continue
        a = out[k]
        if a.shape != (n, *shape) or (dtype is not None and a.dtype != dtype):
            raise _corrupt(path, f"{k} has shape {a.shape} {a.dtype}, expected {(n, *shape)}")
    for k, (dtype, shape) in FINAL_KEYS.items():
        if k in out and (out[k].shape != shape or out[k].dtype != dtype):
            raise _corrupt(path, f"{k} has shape {out[k].shape} {out[k].dtype}, expected {shape}")
    if n < 1 or not out["dones"][-1] or out["dones"][:-1].any():
        raise _corrupt(path, "episode boundary flags are inconsistent")
    if int(out["seed"]) != int(path.stem):
        raise _corrupt(path, f"it holds seed {out['seed']}")
    return out


def episode_meta(ep: dict[str, Any]) -> dict[str, Any]:
    """Manifest entry of an episode: outcome and driving-style metrics."""
    from emts.experts.metrics import count_lane_changes, style_summary

    meta = {k: ep[k] for k in OUTCOME_KEYS if k not in ("expert", "scenario")}
    meta["file"] = f"{EPISODE_DIR}/{int(ep['seed'])}.npz"
    if "expert_control" in ep:
        meta["expert_step_share"] = float(np.mean(ep["expert_control"]))
    if "expert_actions" in ep:  # how far the executed actions strayed from the expert's
        meta["noise_rms"] = [float(v) for v in np.sqrt(np.mean((ep["actions"] - ep["expert_actions"]) ** 2, 0))]
    lc = count_lane_changes(ep["lane_index"], ep["road"])
    meta["style"] = style_summary(ep["speed_mps"], ep["front_dist_m"], lc, float(ep["distance_m"]))
    return meta


@dataclass
class DemoDataset:
    """A dataset directory: its manifest and lazy access to its episodes."""

    root: Path
    manifest: dict[str, Any]

    @classmethod
    def open(cls, root: str | Path) -> "DemoDataset":
        root = Path(root)
        mpath = root / MANIFEST
        if not mpath.is_file():
            raise UserError(f"{root} is not an expert dataset (no {MANIFEST}); create it with `emts experts collect`")
        try:
            manifest = json.loads(mpath.read_text())
        except (OSError, ValueError) as exc:
            raise UserError(f"dataset manifest {mpath} is corrupt ({type(exc).__name__}); rerun `emts experts collect` "
                            "with the same arguments to rebuild it") from None
        if manifest.get("format") != FORMAT or manifest.get("format_version") != FORMAT_VERSION:
            raise UserError(f"{mpath} is not a version-{FORMAT_VERSION} {FORMAT} manifest")
        return cls(root, manifest)

    @property
    def expert(self) -> str:
        return self.manifest["expert"]

    @property
    def scenario(self) -> str:
        return self.manifest["scenario"]

    @property
    def episodes(self) -> list[dict[str, Any]]:
        return self.manifest["episodes"]

    @property
    def seeds(self) -> list[int]:
        return [int(e["seed"]) for e in self.episodes]

    def load(self, seed: int, arrays: bool = True) -> dict[str, Any]:
        return read_episode(episode_path(self.root, seed), arrays=arrays)

    def __iter__(self) -> Iterator[dict[str, Any]]:
        for s in self.seeds:
            yield self.load(s)

    def __len__(self) -> int:
        return len(self.episodes)


# -- collection -------------------------------------------------------------------------------
@dataclass(frozen=True)
class CollectRequest:
    expert: str
    env: Any  # EnvConfig
    episodes: int
    out: Path
    seed: int = 0
    workers: int = 1
    learner: str | None = None  # mixed control: an encoder checkpoint or shipped expert name
    expert_share: float = 0.5  # mixed control: chance that the expert takes over at a learner decision
    takeover_steps: int = 20  # mixed control: steps the expert drives once it takes over
    intervene_below: float | None = None  # mixed control: the expert takes over when its throttle is below this
    action_noise: tuple[float, float] | None = None  # noise injection: std of [throttle, steer] noise
    noise_corr: float = 0.9  # noise injection: AR(1) correlation per 0.1 s step

    @property
    def mixed(self) -> dict[str, Any] | None:
        if self.learner is None:
            return None
        mixed = {"learner": self.learner, "expert_share": self.expert_share, "takeover_steps": self.takeover_steps}
        if self.intervene_below is not None:  # absent otherwise: earlier datasets' manifests stay equal
            mixed["intervene_below"] = float(self.intervene_below)
        return mixed

    @property
    def noise(self) -> dict[str, Any] | None:
        if self.action_noise is None:
            return None
        return {"std": [float(v) for v in self.action_noise], "corr": float(self.noise_corr)}


def make_collect_driver(expert: str, mixed: dict[str, Any] | None, noise: dict[str, Any] | None = None):
    from emts.experts.drivers import make_driver

    driver = make_driver(expert)
    if noise is not None:
        return NoisyExpertDriver(driver, tuple(noise["std"]), noise["corr"])
    if mixed is None:
        return driver
    from emts.experts.encoder_agent import EncoderAgent

    spec = mixed["learner"]
    learner = EncoderAgent.load(spec.split(":", 1)[1] if spec.startswith("encoder:") else spec)
    return MixedControlDriver(driver, learner, mixed["expert_share"], mixed["takeover_steps"], mixed.get("intervene_below"))


def dataset_seeds(req: CollectRequest) -> list[int]:
    seeds = [req.seed + i for i in range(req.episodes)]
    if req.seed < 0 or seeds[-1] >= req.env.train_seeds:
        raise UserError(f"demonstrations use training seeds only: --seed {req.seed} with --episodes {req.episodes} "
                        f"needs seeds up to {seeds[-1]}, beyond [0, {req.env.train_seeds})")
    return seeds


_WORKER_DRIVERS: dict[str, Any] = {}


def _collect_in_worker(env, expert: str, seed: int, root: str, mixed: dict[str, Any] | None = None,
                       noise: dict[str, Any] | None = None) -> dict[str, Any]:
    key = json.dumps([expert, mixed, noise], sort_keys=True)
    if key not in _WORKER_DRIVERS:  # an encoder loads once per worker, not once per episode
        _WORKER_DRIVERS[key] = make_collect_driver(expert, mixed, noise)
    ep = record_episode(env, _WORKER_DRIVERS[key], seed)
    write_episode(root, ep)
    return episode_meta(ep)


def build_manifest(root: Path, req: CollectRequest, seeds: list[int], metas: dict[int, dict]) -> dict[str, Any]:
    from emts.config import to_dict

    eps = [metas[s] for s in seeds if s in metas]
    from emts.experts.metrics import pool_styles

    n = len(eps)
    mean = lambda k: float(np.mean([e[k] for e in eps])) if n else 0.0  # noqa: E731
    return {
        "format": FORMAT, "format_version": FORMAT_VERSION, "expert": req.expert, "scenario": req.env.scenario,
        "env_config": to_dict(req.env), "seed_start": req.seed, "episodes_requested": req.episodes,
        "mixed_control": req.mixed, "action_noise": req.noise,
        "complete": n == len(seeds), "missing_seeds": [s for s in seeds if s not in metas],
        "summary": {"episodes": n, "steps": int(sum(e["length"] for e in eps)), "success_rate": mean("success"),
                    "crash_rate": mean("crash"), "out_of_road_rate": mean("out_of_road"), "timeout_rate": mean("timeout"),
                    "completion_rate": mean("route_completion"), "style": pool_styles([e["style"] for e in eps])},
        "episodes": eps, "updated": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }


def _check_existing_manifest(root: Path, req: CollectRequest) -> None:
    mpath = root / MANIFEST
    if not mpath.is_file():
        return
    from emts.config import to_dict

    try:
        old = json.loads(mpath.read_text())
    except (OSError, ValueError):
        return  # rebuilt from the files below
    want = {"expert": req.expert, "scenario": req.env.scenario, "env_config": json.loads(json.dumps(to_dict(req.env))),
            "mixed_control": req.mixed, "action_noise": req.noise}
    for k, v in want.items():
        if old.get(k) != v and not (k in ("mixed_control", "action_noise") and v is None and k not in old):
            raise UserError(f"{root} already holds a dataset with another {k} ({old.get(k)!r} vs {v!r}); "
                            "use another --out directory")


def collect(req: CollectRequest, progress: bool = True) -> dict[str, Any]:
    """Record the missing episodes of a dataset, in parallel workers; returns the manifest."""
    from tqdm import tqdm

    from emts.experts.drivers import make_driver
    from emts.utils.io import atomic_write_json

    make_driver(req.expert)  # fail fast on an unknown name
    if req.learner is not None:
        if not 0.0 < req.expert_share <= 1.0:
            raise UserError(f"--expert-share must lie in (0, 1], got {req.expert_share}")
        if req.takeover_steps < 1:
            raise UserError(f"--takeover-steps must be at least 1, got {req.takeover_steps}")
        if req.intervene_below is not None and not -1.0 < req.intervene_below <= 1.0:
            raise UserError(f"--intervene-below takes a throttle in (-1, 1], got {req.intervene_below}")
        make_collect_driver(req.expert, req.mixed)  # fail fast on a missing or unreadable learner
    if req.intervene_below is not None and req.learner is None:
        raise UserError("--intervene-below is a mixed-control setting: it needs --learner")
    if req.action_noise is not None:
        if req.learner is not None:
            raise UserError("--action-noise and --learner are two ways of leaving the expert's states; use one")
        if len(req.action_noise) != 2 or min(req.action_noise) < 0 or max(req.action_noise) > 1:
            raise UserError(f"--action-noise takes THROTTLE,STEER standard deviations in [0, 1], got {req.action_noise}")
        if not 0.0 <= req.noise_corr < 1.0:
            raise UserError(f"--noise-corr must lie in [0, 1), got {req.noise_corr}")
    root = Path(req.out)
    seeds = dataset_seeds(req)
    _check_existing_manifest(root, req)
    metas: dict[int, dict] = {}
    todo: list[int] = []
    bad: list[str] = []
    for s in seeds:
        p = episode_path(root, s)
        if p.is_file():
            try:
                ep = read_episode(p)
                if ep["expert"] != req.expert or ep["scenario"] != req.env.scenario or \
                        ("expert_control" in ep) != (req.learner is not None) or \
                        ("expert_actions" in ep) != (req.action_noise is not None):
                    raise UserError("another expert, scenario or control mode")
                metas[s] = episode_meta(ep)
                continue
            except UserError:
                bad.append(p.name)
                p.unlink()
        todo.append(s)
    if bad:
        print(f"re-recording {len(bad)} unreadable episode file(s): {', '.join(bad[:5])}{' ...' if len(bad) > 5 else ''}")
    bar = tqdm(total=len(seeds), initial=len(seeds) - len(todo), desc=f"{req.expert} on {req.env.scenario}", unit="ep",
               disable=not progress, dynamic_ncols=True)
    failures: list[str] = []

    def done(meta):
        metas[int(meta["seed"])] = meta
        bar.update(1)
        bar.set_postfix(success=f"{np.mean([m['success'] for m in metas.values()]):.2f}")

    try:
        if todo and req.workers <= 1:
            from emts.envs.scenarios import make_env

            env = make_env(req.env.scenario, config=req.env)
            try:
                for s in todo:
                    done(_collect_in_worker(env, req.expert, s, str(root), req.mixed, req.noise))
            finally:
                env.close()
        elif todo:
            from functools import partial

            from emts.envs.scenarios import make_env
            from emts.envs.vector import ProcessVectorEnv

            with ProcessVectorEnv(partial(make_env, req.env.scenario, req.env), min(req.workers, len(todo))) as venv:
                for k, ok, res in venv.map_unordered(_collect_in_worker, [(req.expert, s, str(root), req.mixed, req.noise) for s in todo]):
                    if ok:
                        done(res)
                    else:
                        failures.append(f"seed {todo[k]}: {res}")
                        bar.update(1)
    finally:
        bar.close()
        manifest = build_manifest(root, req, seeds, metas)
        manifest["worker_failures"] = failures
        atomic_write_json(root / MANIFEST, json_clean(manifest))
    return manifest


def summarize_dataset(root: str | Path) -> dict[str, Any]:
    """Recompute a dataset's summary from its episode files (validating every file)."""
    ds = DemoDataset.open(root)
    from emts.experts.metrics import pool_styles

    eps = [episode_meta(ds.load(s)) for s in ds.seeds]
    n = len(eps)
    mean = lambda k: float(np.mean([e[k] for e in eps])) if n else 0.0  # noqa: E731
    per_task: dict[str, Any] = {}
    for t in sorted({e["task"] for e in eps}):
        sel = [e for e in eps if e["task"] == t]
        per_task[t] = {"episodes": len(sel), "success_rate": float(np.mean([e["success"] for e in sel]))}
    return json_clean({"dir": str(ds.root), "expert": ds.expert, "scenario": ds.scenario, "episodes": n,
            "complete": bool(ds.manifest.get("complete")), "steps": int(sum(e["length"] for e in eps)),
            "seeds": f"{min(ds.seeds)}..{max(ds.seeds)}" if n else "", "success_rate": mean("success"),
            "completion_rate": mean("route_completion"), "crash_rate": mean("crash"),
            "out_of_road_rate": mean("out_of_road"), "timeout_rate": mean("timeout"),
            "mean_length": mean("length"), **{k: v for k, v in pool_styles([e["style"] for e in eps]).items()},
            **({"per_task": per_task} if len(per_task) > 1 else {})})


def json_clean(obj: Any) -> Any:
    """NaN / inf -> None, recursively (strict JSON)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_clean(v) for v in obj]
    return obj
