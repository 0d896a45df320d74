"""``emts render``: episode videos, one frame per decision (docs/render.md).

Each frame is a top-down view around the ego drawn with matplotlib from MetaDrive's road
network (lane surfaces and their solid / broken lines) and the vehicles' poses: headless, no
3-D assets, no network. Drawn on top, all predicted through the kinematic bicycle of the skill
decoder from the ego's pose and speed at the decision:

* the chosen skill's decoded trajectory (black), and the path the car then drove (dotted);
* for search agents, the root's candidate skills, coloured and thickened by their visit share;
* each expert's intention (its latent, decoded); agents without experts of their own (the
  built-in drivers, encoder agents, baselines) show the shipped experts' intentions;
* a caption: policy, seed, step, speed, outcome.

A frame is drawn per decision (T = 10 steps of 0.1 s), not per step, so a GIF of a 60 s
episode has about 60 frames and renders in a few seconds. Writes ``DIR/<name>.gif`` per episode,
``DIR/<name>.mp4`` too when imageio-ffmpeg is installed, and ``DIR/render.json``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from emts.errors import UserError

VIEW_M = 16.0  # half-width of the view around the ego [m] (a 1 s skill at 30 km/h is 8 m long)
FIG_PX = 560  # frame side in pixels (a multiple of 16, as MP4 encoders want)
AXES_H = 0.9  # share of the frame height below the caption
DPI = 80
EXPERT_COLOURS = ("#ffff33", "#e41a1c", "#f781bf", "#a65628", "#ff7f00")
CANDIDATE_CMAP = "winter"  # blue (few visits) -> green (most); distinct from the experts' colours
ROAD_GREY, LINE_WHITE, GRASS = "#5f6368", "#f5f5f5", "#dfe8d8"


class Car(NamedTuple):
    x: float
    y: float
    heading: float
    length: float
    width: float


class Scene(NamedTuple):
    """The world at a decision: the ego's pose and speed and every car's box."""

    ego: Car
    speed_mps: float
    others: tuple[Car, ...]


class Frame(NamedTuple):
    scene: Scene
    caption: str
    chosen: np.ndarray | None  # [T, 2] world xy of the chosen skill, as decoded
    driven: np.ndarray | None  # [n, 2] world xy the ego then drove
    candidates: tuple[tuple[np.ndarray, float], ...]  # (xy [T, 2], visit share) per root child
    experts: tuple[tuple[str, np.ndarray], ...]  # (name, xy [T, 2]) per expert


# -- the world ---------------------------------------------------------------------------------
def _car(v) -> Car:
    x, y = v.position
    return Car(float(x), float(y), float(v.heading_theta), float(getattr(v, "top_down_length", 4.5)),
               float(getattr(v, "top_down_width", 1.85)))


def snapshot(env) -> Scene:
    ego = env.vehicle
    others = tuple(_car(v) for v in env.metadrive.engine.traffic_manager.vehicles if v is not ego)
    return Scene(_car(ego), float(ego.speed), others)


def road_geometry(env, step_m: float = 2.0) -> tuple[list[np.ndarray], list[tuple[np.ndarray, str]]]:
    """Lane surface polygons and lane lines ``(xy [n, 2], "solid" | "broken")`` of the current map."""
    rn = env.metadrive.engine.current_map.road_network
    polygons, lines = [], []
    for lane in rn.get_all_lanes():
        n = max(2, int(np.ceil(lane.length / step_m)) + 1)
        s = np.linspace(0.0, lane.length, n)
        centre = np.array([lane.position(si, 0.0) for si in s], dtype=np.float64)  # [n, 2]
        heading = np.array([lane.heading_theta_at(si) for si in s])
        left = np.stack([-np.sin(heading), np.cos(heading)], -1)  # unit normal to the lane's left
        half = 0.5 * np.array([lane.width_at(si) for si in s])[:, None]
        edge_l, edge_r = centre + half * left, centre - half * left
        polygons.append(np.concatenate([edge_l, edge_r[::-1]]))
        for edge, kind in zip((edge_l, edge_r), getattr(lane, "line_types", ()) or ()):
            name = str(kind).upper()
            if "BROKEN" in name:
                lines.append((edge, "broken"))
            elif any(w in name for w in ("SOLID", "CONTINUOUS", "BOUNDARY", "SIDE")):
                lines.append((edge, "solid"))
    return polygons, lines


def to_world(states: np.ndarray, ego: Car) -> np.ndarray:
    """Decoder-frame states ``[..., T, 4]`` (start pose at the origin, heading 0) -> world xy ``[..., T, 2]``."""
    c, s = np.cos(ego.heading), np.sin(ego.heading)
    x, y = states[..., 0], states[..., 1]
    return np.stack([ego.x + c * x - s * y, ego.y + s * x + c * y], -1)


def predicted_paths(actions: np.ndarray, scene: Scene, params=None) -> np.ndarray:
    """``[..., T, 2]`` actions -> world xy ``[..., T + 1, 2]`` (the start included) via the bicycle."""
    from emts.motion.bicycle import DEFAULT_PARAMS, initial_state, rollout_np

    actions = np.asarray(actions, dtype=np.float64)
    states = rollout_np(initial_state(np.full(actions.shape[:-2], scene.speed_mps)), actions, params or DEFAULT_PARAMS)
    xy = to_world(states, scene.ego)
    start = np.broadcast_to(np.array([scene.ego.x, scene.ego.y]), xy.shape[:-2] + (1, 2))
    return np.concatenate([start, xy], -2)


# -- drawing -----------------------------------------------------------------------------------
class FrameDrawer:
    """One matplotlib figure per episode (the road drawn once); ``draw(frame) -> RGB [H, W, 3]``."""

    def __init__(self, polygons, lines, view_m: float = VIEW_M, px: int = FIG_PX):
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.collections import LineCollection, PolyCollection
        from matplotlib.figure import Figure

        self.view_m = view_m
        self.fig = Figure(figsize=(px / DPI, px / DPI), dpi=DPI)
        self.canvas = FigureCanvasAgg(self.fig)
        ax = self.ax = self.fig.add_axes((0.0, 0.0, 1.0, AXES_H))
        ax.set_facecolor(GRASS)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.add_collection(PolyCollection(polygons, facecolors=ROAD_GREY, edgecolors=ROAD_GREY, linewidths=0.5, zorder=1))
        solid = [xy for xy, k in lines if k == "solid"]
        broken = [xy for xy, k in lines if k == "broken"]
        ax.add_collection(LineCollection(solid, colors=LINE_WHITE, linewidths=1.6, zorder=2))
        ax.add_collection(LineCollection(broken, colors=LINE_WHITE, linewidths=1.0, linestyles=(0, (3, 4)), zorder=2))
        self.caption = self.fig.text(0.01, 0.975, "", fontsize=10, family="monospace", va="center")
        self.legend = None
        self.dynamic: list = []

    def _box(self, car: Car, colour: str, z: int):
        from matplotlib.patches import Polygon

        c, s = np.cos(car.heading), np.sin(car.heading)
        hl, hw = car.length / 2, car.width / 2
        corners = np.array([[hl, hw], [hl, -hw], [-hl, -hw], [-hl, hw]])
        xy = np.stack([car.x + c * corners[:, 0] - s * corners[:, 1], car.y + s * corners[:, 0] + c * corners[:, 1]], -1)
        return self.ax.add_patch(Polygon(xy, closed=True, facecolor=colour, edgecolor="black", linewidth=0.6, zorder=z))

    def draw(self, frame: Frame) -> np.ndarray:
        from matplotlib import colormaps

        for artist in self.dynamic:
            artist.remove()
        self.dynamic = []
        ax, add = self.ax, self.dynamic.append
        ego = frame.scene.ego
        for car in frame.scene.others:
            if abs(car.x - ego.x) < self.view_m + 6 and abs(car.y - ego.y) < self.view_m + 6:
                add(self._box(car, "#4a78c2", 3))
        add(self._box(ego, "#f28e2b", 6))
        cmap = colormaps[CANDIDATE_CMAP]
        for xy, share in sorted(frame.candidates, key=lambda c: c[1]):
            if share > 0:
                add(ax.plot(xy[:, 0], xy[:, 1], color=cmap(min(1.0, share * 1.5)), lw=0.8 + 4.0 * share,
                            alpha=0.9, zorder=7, solid_capstyle="round")[0])
            else:
                add(ax.plot(xy[:, 0], xy[:, 1], color="#bbbbbb", lw=0.6, alpha=0.7, zorder=7)[0])
        names = []
        for i, (name, xy) in enumerate(frame.experts):
            col = EXPERT_COLOURS[i % len(EXPERT_COLOURS)]
            add(ax.plot(xy[:, 0], xy[:, 1], color=col, lw=2.0, ls=(0, (3, 1.5)), zorder=9)[0])
            add(ax.plot(xy[-1:, 0], xy[-1:, 1], "o", color=col, ms=5, mec="black", mew=0.5, zorder=9)[0])
            names.append(name)
        if frame.driven is not None and len(frame.driven) > 1:
            add(ax.plot(frame.driven[:, 0], frame.driven[:, 1], color="white", lw=1.4, ls=":", zorder=8)[0])
        if frame.chosen is not None:
            add(ax.plot(frame.chosen[:, 0], frame.chosen[:, 1], color="black", lw=2.2, zorder=10)[0])
            add(ax.plot(frame.chosen[-1:, 0], frame.chosen[-1:, 1], "o", color="black", ms=4, zorder=10)[0])
        ax.set_xlim(ego.x - self.view_m, ego.x + self.view_m)
        ax.set_ylim(ego.y - self.view_m * AXES_H, ego.y + self.view_m * AXES_H)
        self.caption.set_text(frame.caption)
        if self.legend is None and (names or frame.chosen is not None):
            self.legend = self._legend(names, frame.chosen is not None, bool(frame.candidates))
        self.canvas.draw()
        return np.asarray(self.canvas.buffer_rgba())[..., :3].copy()

    def _legend(self, names: list[str], chosen: bool, search: bool):
        from matplotlib import colormaps
        from matplotlib.lines import Line2D

        handles = [Line2D([], [], color="black", lw=2.2, label="chosen skill")] if chosen else []
        handles.append(Line2D([], [], color="#bbbbbb", lw=1.4, ls=":", label="driven"))
        if search:
            handles.append(Line2D([], [], color=colormaps[CANDIDATE_CMAP](0.8), lw=3, label="candidates (visit share)"))
        handles += [Line2D([], [], color=EXPERT_COLOURS[i % len(EXPERT_COLOURS)], lw=2.0, ls=(0, (3, 1.5)), label=n)
                    for i, n in enumerate(names)]
        return self.fig.legend(handles=handles, loc="upper left", bbox_to_anchor=(0.0, 0.958), ncol=3, fontsize=7,
                               frameon=False, handlelength=2.2, columnspacing=1.0, borderaxespad=0.2)


# -- writing -----------------------------------------------------------------------------------
def write_gif(frames: list[np.ndarray], path: Path, fps: float, hold_last_s: float = 1.5) -> Path:
    from PIL import Image

    from emts.utils.io import atomic_path

    ms = int(round(1000 / fps))
    images = [Image.fromarray(f).convert("P", palette=Image.Palette.ADAPTIVE, colors=256) for f in frames]
    durations = [ms] * (len(images) - 1) + [max(ms, int(hold_last_s * 1000))]
    with atomic_path(path) as tmp:
        images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:], duration=durations, loop=0,
                       optimize=False, disposal=1)
    return path


def mp4_available() -> bool:
    try:
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        return False
    return True


def write_mp4(frames: list[np.ndarray], path: Path, fps: float, hold_last_s: float = 1.5) -> Path:
    import imageio_ffmpeg

    from emts.utils.io import atomic_path

    h, w = frames[0].shape[:2]
    extra = int(round(hold_last_s * fps))
    with atomic_path(path) as tmp:
        gen = imageio_ffmpeg.write_frames(str(tmp), (w, h), fps=fps, codec="libx264", pix_fmt_out="yuv420p",
                                          macro_block_size=16, ffmpeg_log_level="error", output_params=["-f", "mp4"])
        gen.send(None)
        for f in frames + [frames[-1]] * extra:
            gen.send(np.ascontiguousarray(f))
        gen.close()
    return path


# -- driving -----------------------------------------------------------------------------------
def outcome_of(info: dict) -> str:
    for key, word in (("success", "success"), ("crash", "crash"), ("out_of_road", "out of road"), ("timeout", "timeout")):
        if info.get(key):
            return word
    return "driving"


class _ShippedExperts:
    """The shipped expert encoders + skill decoder: intentions for policies without experts of their own."""

    def __init__(self):
        from emts.experts.encoder import ExpertEnsemble
        from emts.experts.encoder import resolve_decoder

        self.ensemble = ExpertEnsemble.load_default()
        self.decoder = resolve_decoder(None)

    def proposals(self, obs: np.ndarray, speed: float) -> list[tuple[str, np.ndarray]]:
        import torch

        with torch.no_grad():
            lat = self.ensemble.latents(np.asarray(obs)[None], torch.tensor([speed]))[0]  # [N, d]
            acts = self.decoder.actions(lat, torch.full((len(lat),), speed)).numpy()  # [N, T, 2]
        return list(zip(self.ensemble.names, acts))


class Policy:
    """A policy spec for rendering: a built-in driver (per-step, reads the simulator) or an
    :func:`emts.load_agent` agent (skills, explained)."""

    def __init__(self, spec: str):
        from emts.experts.drivers import BUILTIN_DRIVERS, make_driver

        self.spec = spec
        self.driver = self.agent = None
        if spec in BUILTIN_DRIVERS:
            self.driver = make_driver(spec)
        else:
            from emts.api import load_agent

            try:
                self.agent = load_agent(spec)
            except UserError as exc:
                if spec.startswith(("encoder:", "pretrained:")) or Path(spec).exists():
                    raise
                raise UserError(f"unknown policy {spec!r}: use a built-in driver ({', '.join(BUILTIN_DRIVERS)}), "
                                "encoder:PATH, pretrained:SCENARIO, or an existing run directory / checkpoint") from exc
        self._shipped = None

    def shipped(self) -> _ShippedExperts:
        if self._shipped is None:
            self._shipped = _ShippedExperts()
        return self._shipped


def _slug(spec: str) -> str:
    p = Path(spec)
    name = p.name if p.exists() else spec
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", name).strip("-.") or "policy"


def render_episode(env, policy: Policy, seed: int, horizon: int = 10, max_decisions: int | None = None) -> tuple[list[Frame], dict]:
    """Drive one episode; returns its frames (one per decision, plus the final scene) and outcome."""
    obs, info = env.reset(seed=seed)
    if policy.agent is not None:
        policy.agent.reset(seed)
    else:
        policy.driver.reset(env, seed)
    drawer_frames: list[Frame] = []
    steps, decisions = 0, 0
    speed_kmh = 3.6 * float(info.get("speed_mps", 0.0))
    done = False
    while not done:
        scene = snapshot(env)
        chosen, candidates, experts = None, (), ()
        if policy.agent is not None:
            skill = policy.agent.act(obs, info)
            ex = policy.agent.explain()
            chosen = predicted_paths(skill, scene)
            if ex["latent"] is not None and len(ex["children"]):
                acts = policy.agent.skill_actions(ex["children"], scene.speed_mps)
                paths = predicted_paths(acts, scene)
                candidates = tuple((paths[k], float(ex["visit_share"][k])) for k in range(len(paths)) if ex["valid"][k])
            props = [(e["name"], e["actions"]) for e in ex["experts"]]
            if len(props) < 2:  # an encoder agent (one expert) or a baseline: show the shipped experts too
                props = policy.shipped().proposals(obs, scene.speed_mps)
            actions = list(skill)
            per_step = len(actions) == 1  # a MuZero-style baseline: one frame per T of its steps
            if per_step:
                chosen = None
        else:
            props = policy.shipped().proposals(obs, scene.speed_mps)
            actions, per_step = None, True
        experts = tuple((name, predicted_paths(a, scene)) for name, a in props)
        driven = [(scene.ego.x, scene.ego.y)]
        k = 0
        while True:  # one decision: the skill's T actions, or T steps of a per-step driver / baseline
            if not per_step:
                a = actions[k]
            elif k == 0 and actions is not None:
                a = actions[0]
            else:
                a = policy.driver.act(obs, env) if policy.driver is not None else policy.agent.act(obs, info)[0]
            obs, _, term, trunc, info = env.step(a)
            steps += 1
            k += 1
            driven.append(tuple(env.vehicle.position))
            done = bool(term or trunc)
            if done or k >= (horizon if per_step else len(actions)):
                break
        decisions += 1
        caption = (f"{policy.spec[-28:]} seed {seed}  step {steps - k:4d}  {speed_kmh:5.1f} km/h  "
                   f"{'driving' if not done else outcome_of(info)}")
        drawer_frames.append(Frame(scene, caption, chosen, np.asarray(driven), candidates, experts))
        speed_kmh = float(info["speed_kmh"])
        if max_decisions is not None and decisions >= max_decisions and not done:
            break
    final = snapshot(env)
    outcome = outcome_of(info) if done else "stopped (--max-decisions)"
    drawer_frames.append(Frame(final, f"{policy.spec[-28:]} seed {seed}  step {steps:4d}  {speed_kmh:5.1f} km/h  {outcome}",
                               None, None, (), ()))
    return drawer_frames, {"seed": int(seed), "outcome": outcome, "steps": steps, "decisions": decisions,
                           "route_completion": float(info.get("route_completion", 0.0)), "task": info.get("task")}


@dataclass(frozen=True)
class RenderRequest:
    env: Any  # EnvConfig
    policy: str
    episodes: int
    out: Path
    seed: int = 0
    fps: float = 4.0
    max_decisions: int | None = None
    mp4: bool = True


def check_writable(out: Path) -> None:
    """Create ``out`` and prove a file can be written there, before any driving."""
    import tempfile

    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out, prefix=".emts-render-probe-"):
            pass
    except OSError as exc:
        raise UserError(f"cannot write to --out {out}: {exc.strerror or type(exc).__name__}; choose a writable folder") from None


def render(req: RenderRequest, progress: bool = True) -> dict[str, Any]:
    from tqdm import tqdm

    from emts.envs.scenarios import make_env
    from emts.evaluation.evaluate import eval_seeds
    from emts.utils.io import atomic_write_json
    from emts.utils.run_info import write_run_info

    if req.episodes < 1:
        raise UserError("--episodes must be at least 1")
    if req.fps <= 0:
        raise UserError("--fps must be positive")
    if req.max_decisions is not None and req.max_decisions < 1:
        raise UserError("--max-decisions must be at least 1")
    out = Path(req.out)
    policy = Policy(req.policy)  # a bad spec or folder fails here, before MetaDrive starts
    check_writable(out)
    horizon = 10  # steps per frame of per-step policies (drivers, MuZero-style baselines): the skill length
    if policy.driver is not None or policy.agent.decoder is None:
        horizon = int(policy.shipped().decoder.horizon)
    mp4 = req.mp4 and mp4_available()
    env = make_env(req.env.scenario, config=req.env)
    episodes = []
    bar = tqdm(eval_seeds(req.env, req.episodes, req.seed), desc=f"render {req.policy} on {req.env.scenario}",
               unit="ep", disable=not progress, dynamic_ncols=True)
    try:
        for seed in bar:
            frames, result = render_episode(env, policy, seed, horizon, req.max_decisions)
            drawer = FrameDrawer(*road_geometry(env))
            images = [drawer.draw(f) for f in frames]
            name = f"{req.env.scenario}_{_slug(req.policy)}_seed{seed}"
            files = [str(write_gif(images, out / f"{name}.gif", req.fps))]
            if mp4:
                files.append(str(write_mp4(images, out / f"{name}.mp4", req.fps)))
            episodes.append({**result, "frames": len(images), "files": files})
            bar.set_postfix(outcome=result["outcome"])
    finally:
        bar.close()
        env.close()
    summary = {"scenario": req.env.scenario, "policy": req.policy, "episodes": episodes, "fps": req.fps,
               "mp4": mp4}
    atomic_write_json(out / "render.json", summary)
    write_run_info(out, req.env, req.seed, policy=req.policy)
    return summary


def cmd_render(args) -> int:
    from emts.evaluation.cli import load_env_config

    cfg = load_env_config(args, args.scenario)
    summary = render(RenderRequest(cfg, args.policy, args.episodes, Path(args.out), args.seed, args.fps,
                                   args.max_decisions, not args.no_mp4))
    for ep in summary["episodes"]:
        print(f"seed {ep['seed']}: {ep['outcome']} after {ep['decisions']} decisions ({ep['steps']} steps), "
              f"completion {ep['route_completion']:.2f} -> {', '.join(ep['files'])}")
    if not summary["mp4"] and not args.no_mp4:
        print("no MP4 (install imageio-ffmpeg for MP4 next to the GIF)")
    return 0


def register(sub) -> None:
    from emts.evaluation.cli import _add_env_flags

    p = sub.add_parser("render", help="episode videos: top-down view, chosen skill, candidates, expert intentions",
                       description="Drive held-out episodes and write one GIF (and MP4) per episode, one frame per "
                                   "decision: the road around the ego, the chosen skill's trajectory, the search's "
                                   "candidate skills coloured by visit share, each expert's intention, a caption.")
    p.add_argument("--scenario", required=True, help="highway, roundabout or intersection")
    p.add_argument("--policy", required=True,
                   help="a built-in driver (e.g. expert-aggressive), encoder:PATH, pretrained:SCENARIO, or a run dir")
    p.add_argument("--episodes", type=int, default=1, help="episodes (held-out seeds)")
    p.add_argument("--seed", type=int, default=0, help="offset into the held-out seed range")
    p.add_argument("--out", required=True, help="output folder for the GIFs / MP4s and render.json")
    p.add_argument("--fps", type=float, default=4.0, help="frames (decisions) per second of video")
    p.add_argument("--max-decisions", type=int, default=None, help="stop an episode after this many decisions")
    p.add_argument("--no-mp4", action="store_true", help="write the GIF only")
    _add_env_flags(p)
    p.set_defaults(func=cmd_render)
