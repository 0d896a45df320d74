"""``emts skills ...`` and ``emts bench skills`` commands.

``register(subparsers)`` adds ``skills`` with ``build``, ``train``, ``eval``, ``plot`` and
``calibrate``; ``register_bench(bench_subparsers)`` adds ``skills`` to ``emts bench``. Each
parser sets ``func`` (called with the parsed args). Heavy imports (torch, MetaDrive) happen
inside the handlers. Until the lead wires these in: ``python -m emts.skills.cli skills ...``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# --------------------------------------------------------------------------------------------
def _load_or_build_library(path: str | None, lib_config: dict | None = None):
    from emts.config import from_dict
    from emts.motion.library import LibraryConfig, build_library, load_library

    if path:
        return load_library(path)
    cfg = from_dict(LibraryConfig, lib_config or {})
    _log("no --library given: building the default library in memory (about 15 s; save one with `emts skills build`)")
    return build_library(cfg, log=_log)


def _model(path: str | None):
    from emts.skills.vae import load_default_model, load_skill_model

    return load_skill_model(path) if path else load_default_model()


def _heldout(model, lib):
    """The held-out split the model was trained with (from its checkpoint metadata)."""
    train = (getattr(model, "metadata", {}) or {}).get("train", {})
    share, seed = float(train.get("test_share", 0.1)), int(train.get("split_seed", 0))
    if share <= 0:
        return lib
    return lib.split(share, seed)[1]


def _cmd_build(args) -> int:
    from emts.config import load_config, overrides_from_args
    from emts.motion.library import LibraryConfig, build_library, save_library

    cfg = load_config(LibraryConfig, args.config_file, overrides_from_args(args))
    lib = build_library(cfg, log=_log)
    save_library(lib, args.out)
    _log(f"wrote {args.out}: {len(lib)} trajectories, {json.dumps(lib.counts())}")
    return 0


def _cmd_train(args) -> int:
    from emts.config import load_config, overrides_from_args
    from emts.skills.train import SkillTrainConfig, train

    cfg = load_config(SkillTrainConfig, args.config_file, overrides_from_args(args))
    lib = _load_or_build_library(args.library)
    _, metrics = train(cfg, lib, args.out, progress=not args.no_progress, log=_log)
    print(json.dumps(metrics.get("heldout", {}).get("overall", metrics["final_train"]), indent=2))
    return 0


def _cmd_eval(args) -> int:
    from emts.skills.evaluate import coverage, reachable_behaviours, reconstruction_errors, sim_check
    from emts.utils.io import atomic_write_json

    model = _model(args.checkpoint)
    lib = _load_or_build_library(args.library, (model.metadata or {}).get("library"))
    test = _heldout(model, lib)
    result = {"checkpoint": str(args.checkpoint or "shipped default"), "n_heldout": len(test),
              "reconstruction": reconstruction_errors(model, test)}
    if args.coverage_latents > 0:
        cov = coverage(model, test, n_latents=args.coverage_latents, max_trajectories=args.coverage_n,
                       refine_steps=args.coverage_refine)
        result["coverage"] = cov
        result["reachable"] = reachable_behaviours(cov)
    if args.sim:
        from tqdm import tqdm

        with tqdm(total=2 * args.sim_n, desc="MetaDrive check", unit="skill", disable=args.json) as bar:
            result["sim"] = sim_check(model, test, n=args.sim_n, pin_dynamics=args.pin_dynamics, progress=bar.update)
    if args.out:
        atomic_write_json(args.out, result)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        _print_eval(result)
    return 0


def _print_eval(r) -> None:
    rec = r["reconstruction"]
    o = rec["overall"]
    print(f"held-out reconstruction ({o['n']} trajectories): ADE {o['ade_m']:.3f} m, FDE {o['fde_m']:.3f} m, "
          f"action MSE {o['action_mse']:.4f}, worst family {rec['worst_family']['name']} "
          f"({rec['worst_family']['ade_ratio']:.2f}x overall ADE)")
    print(f"  {'family':18s} {'n':>5s} {'ADE m':>7s} {'FDE m':>7s} {'act MSE':>8s}")
    for name, f in rec["families"].items():
        print(f"  {name:18s} {f['n']:5d} {f['ade_m']:7.3f} {f['fde_m']:7.3f} {f['action_mse']:8.4f}")
    if "coverage" in r:
        c = r["coverage"]
        shares = ", ".join(f"{k} {v:.1%}" for k, v in c["overall"].items() if k.startswith("ade"))
        print(f"coverage ({c['n_trajectories']} trajectories, {c['n_latents']} latents each): {shares}")
        print(f"  reachable: {r['reachable']}")
    if "sim" in r:
        s = r["sim"]
        for name in ("random_z", "library_z"):
            if name in s:
                x = s[name]
                print(f"MetaDrive open-loop ({name}, v0 {s['v0_range'][0]:g}-{s['v0_range'][1]:g} m/s, n={x['n']}): "
                      f"FDE {x['fde_m']:.3f} m (p90 {x['fde_p90_m']:.3f}), ADE {x['ade_m']:.3f} m, "
                      f"{x['share_fde<=0.5']:.1%} within 0.5 m")


def _cmd_plot(args) -> int:
    from emts.skills.plots import plot_all

    model = _model(args.checkpoint)
    lib = _load_or_build_library(args.library, (model.metadata or {}).get("library"))
    paths = plot_all(model, lib, args.out, test_lib=_heldout(model, lib))
    for p in paths:
        print(p)
    return 0


def _cmd_calibrate(args) -> int:
    import dataclasses

    import numpy as np
    from tqdm import tqdm

    from emts.motion import calibrate as cal
    from emts.motion.bicycle import DEFAULT_PARAMS
    from emts.motion.metadrive_rollout import PINNED_DEFAULT_DYNAMICS
    from emts.utils.io import atomic_write_json
    from emts.utils.run_info import write_run_info

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_run_info(out, {"trials": args.trials, "test_trials": args.test_trials}, args.seed)
    sets = {}
    with tqdm(total=args.trials + 2 * args.test_trials, desc="MetaDrive trials", unit="trial",
              disable=args.no_progress) as bar:
        sets["fit"] = cal.collect(args.trials, seed=args.seed, scenario_seed=0, progress=bar.update)
        sets["test_default"] = cal.collect(args.test_trials, seed=args.seed + 1, scenario_seed=1000, progress=bar.update)
        sets["test_pinned"] = cal.collect(args.test_trials, seed=args.seed + 2, scenario_seed=2000,
                                          pin_dynamics=PINNED_DEFAULT_DYNAMICS, progress=bar.update)
    for name, data in sets.items():
        np.savez_compressed(out / f"trials_{name}.npz", **data)
    fitted = cal.fit(sets["fit"], log=_log)
    report = {"fitted": fitted.to_dict(), "package_default": DEFAULT_PARAMS.to_dict(),
              "pinned_dynamics": PINNED_DEFAULT_DYNAMICS, "slip_limit_rad": cal.SLIP_LIMIT,
              "errors_fitted": {k: cal.errors(v, fitted) for k, v in sets.items() if k != "fit"},
              "errors_package_default": {k: cal.errors(v, DEFAULT_PARAMS) for k, v in sets.items() if k != "fit"}}
    atomic_write_json(out / "calibration.json", report)
    e = report["errors_fitted"]
    for k, v in e.items():
        print(f"{k}: one-step position error {v['one_step']['pos_m']:.4f} m; 10-step ADE {v['10_step']['ade_m']:.3f} m, "
              f"FDE {v['10_step']['fde_m']:.3f} m (p90 {v['10_step']['fde_p90_m']:.3f}); {v['share_excluded']:.1%} trials excluded")
    changed = {k: (getattr(DEFAULT_PARAMS, k), getattr(fitted, k)) for k in fitted.to_dict()
               if dataclasses.asdict(fitted)[k] != dataclasses.asdict(DEFAULT_PARAMS)[k]}
    print(f"fitted parameters written to {out / 'calibration.json'}"
          + (f"; differ from the package default in {sorted(changed)}" if changed else "; identical to the package default"))
    return 0


def _cmd_bench(args) -> int:
    from emts.skills.evaluate import bench_decode

    r = bench_decode(_model(args.checkpoint), n=args.n, repeats=args.repeats, threads=args.threads)
    if args.json:
        print(json.dumps(r, indent=2))
    else:
        print(f"skills: decode {r['n_latents']} latents -> actions + states: {r['decode_ms_median']:.2f} ms median "
              f"({r['per_latent_us']:.2f} us/latent, {r['threads']} thread(s); actions only {r['actions_only_ms']:.2f} ms)")
    return 0


# --------------------------------------------------------------------------------------------
def register(subparsers) -> argparse.ArgumentParser:
    """Add ``skills`` (with build/train/eval/plot/calibrate) to an argparse subparsers object."""
    from emts.config import add_config_args
    from emts.motion.library import LibraryConfig
    from emts.skills.train import SkillTrainConfig

    p = subparsers.add_parser("skills", help="motion-primitive library and skill latent space (TaEc)",
                              description="Motion-primitive library, skill VAE, calibration of the bicycle model.")
    sub = p.add_subparsers(dest="skills_command", metavar="COMMAND", required=True)

    b = sub.add_parser("build", help="generate the motion-primitive library (npz)")
    b.add_argument("--out", required=True, help="output .npz path")
    add_config_args(b, LibraryConfig)
    b.set_defaults(func=_cmd_build)

    t = sub.add_parser("train", help="train the skill VAE on a library")
    t.add_argument("--library", default=None, help="library .npz (default: build the default library in memory)")
    t.add_argument("--out", required=True, help="output directory (checkpoint, metrics, losses.csv, tb/)")
    t.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_config_args(t, SkillTrainConfig)
    t.set_defaults(func=_cmd_train)

    e = sub.add_parser("eval", help="reconstruction, coverage and (--sim) MetaDrive check of a skill model")
    e.add_argument("--checkpoint", default=None, help="skill VAE .safetensors (default: the shipped one)")
    e.add_argument("--library", default=None, help="library .npz (default: rebuild the one the model was trained on)")
    e.add_argument("--json", action="store_true", help="print the results as JSON")
    e.add_argument("--out", default=None, help="also write the results to this JSON file")
    e.add_argument("--coverage-latents", type=int, default=2048, help="latents decoded per trajectory for coverage (0: skip)")
    e.add_argument("--coverage-n", type=int, default=1000, help="held-out trajectories checked for coverage")
    e.add_argument("--coverage-refine", type=int, default=0, help="gradient steps on z after the best sample")
    e.add_argument("--sim", action="store_true", help="execute decoded actions open loop in MetaDrive and compare")
    e.add_argument("--sim-n", type=int, default=200, help="skills per MetaDrive check set")
    e.add_argument("--pin-dynamics", action="store_true",
                   help="fix MetaDrive's per-seed engine/brake force at the middle of its range")
    e.set_defaults(func=_cmd_eval)

    pl = sub.add_parser("plot", help="PNG pictures of the library and the latent space")
    pl.add_argument("--out", required=True, help="output directory")
    pl.add_argument("--checkpoint", default=None, help="skill VAE .safetensors (default: the shipped one)")
    pl.add_argument("--library", default=None, help="library .npz (default: rebuild)")
    pl.set_defaults(func=_cmd_plot)

    c = sub.add_parser("calibrate", help="fit the bicycle model to MetaDrive's default vehicle")
    c.add_argument("--out", required=True, help="output directory (calibration.json, trial npz files)")
    c.add_argument("--trials", type=int, default=2000, help="open-loop trials (20 steps each) for the fit")
    c.add_argument("--test-trials", type=int, default=600, help="held-out trials per test set")
    c.add_argument("--seed", type=int, default=0, help="seed of the control sequences")
    c.add_argument("--no-progress", action="store_true", help="no progress bar")
    c.set_defaults(func=_cmd_calibrate)
    return p


def register_bench(bench_subparsers) -> argparse.ArgumentParser:
    """Add ``skills`` to ``emts bench``: time decoding latents to actions + states."""
    p = bench_subparsers.add_parser("skills", help="decode N latents to actions + states (ms)")
    p.add_argument("--n", type=int, default=1000, help="latents per decode call")
    p.add_argument("--repeats", type=int, default=20, help="timed repetitions (median reported)")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    p.add_argument("--checkpoint", default=None, help="skill VAE .safetensors (default: the shipped one)")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=_cmd_bench)
    return p


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m emts.skills.cli")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    register(sub)
    bench = sub.add_parser("bench", help="benchmarks")
    register_bench(bench.add_subparsers(dest="bench_command", metavar="BENCH", required=True))
    return parser


def main(argv=None) -> int:
    from emts.errors import UserError

    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exc.exit_code


if __name__ == "__main__":
    sys.exit(main())
