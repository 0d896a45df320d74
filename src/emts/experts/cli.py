"""``emts experts collect | summary | train | eval | plot``."""

from __future__ import annotations

from pathlib import Path


def _env_config(args):
    from emts.evaluation.cli import load_env_config

    return load_env_config(args, args.scenario)


def _noise_std(text: str | None) -> tuple[float, float] | None:
    from emts.errors import UserError

    if text is None:
        return None
    try:
        thr, steer = (float(v) for v in text.split(","))
    except ValueError:
        raise UserError(f"--action-noise takes THROTTLE,STEER (two numbers), got {text!r}") from None
    return thr, steer


def cmd_collect(args) -> int:
    from emts.errors import UserError
    from emts.experts.dataset import CollectRequest, collect

    if args.episodes < 1:
        raise UserError("--episodes must be at least 1")
    req = CollectRequest(args.expert, _env_config(args), args.episodes, Path(args.out), args.seed, args.workers,
                         learner=args.learner, expert_share=args.expert_share, takeover_steps=args.takeover_steps,
                         intervene_below=args.intervene_below, action_noise=_noise_std(args.action_noise),
                         noise_corr=args.noise_corr)
    manifest = collect(req)
    s = manifest["summary"]
    print(f"{manifest['expert']} on {manifest['scenario']}: {s['episodes']}/{args.episodes} episodes, {s['steps']} steps, "
          f"success {s['success_rate']:.2f}, crash {s['crash_rate']:.2f}, timeout {s['timeout_rate']:.2f} -> {args.out}")
    if manifest["missing_seeds"]:
        print(f"missing seeds (worker failures; rerun to retry): {manifest['missing_seeds']}")
        return 1
    if args.format == "minari":
        return _export(args.out, str(Path(args.out) / "minari"), None, None, replace=True)
    return 0


def _export(data: str, out: str, name: str | None, decoder: str | None, replace: bool = False) -> int:
    from emts.experts.minari_io import export_minari

    r = export_minari(data, out, name, decoder, replace=replace)
    print(f"Minari dataset {r['dataset_id']}: {r['episodes']} episodes, {r['steps']} steps -> {r['path']} "
          f"(read it with MINARI_DATASETS_PATH={r['root']} and minari.load_dataset('{r['dataset_id']}'))")
    return 0


def cmd_export(args) -> int:
    return _export(args.data, args.out, args.dataset_id, args.decoder)


def cmd_summary(args) -> int:
    from emts.cli import print_result
    from emts.experts.dataset import summarize_dataset

    rows = [summarize_dataset(d) for d in args.dirs]
    if args.json:
        import json
        import sys

        sys.stdout.write(json.dumps(rows[0] if len(rows) == 1 else rows, sort_keys=True) + "\n")
        return 0
    for r in rows:
        print_result(r, False)
        print()
    return 0


def _train_config(args):
    from emts.config import from_dict, overrides_from_args, parse_override, read_yaml, _set_nested
    from emts.experts.train import EncoderTrainConfig

    data = {}
    if getattr(args, "config_file", None):
        data = dict(read_yaml(args.config_file).get("train", {}))
    for o in overrides_from_args(args, "train."):
        _set_nested(data, *parse_override(o))
    return from_dict(EncoderTrainConfig, data, "train.")


def cmd_train(args) -> int:
    from emts.experts.train import run_training

    cfg = _train_config(args)
    meta = run_training(args.data, args.out, cfg, args.decoder)
    m = meta["metrics"]
    print(f"{meta['expert']}: {meta['data']['train_windows']} train / {meta['data']['val_windows']} val windows; "
          f"val action MSE {m['val_mse']:.4f} (best latent {m['oracle_mse']:.4f}, repeat first action "
          f"{m['repeat_first_mse']:.4f}, mean window {m['mean_action_mse']:.4f}); sigma {[round(s, 3) for s in m['sigma']]}"
          f" -> {args.out}")
    return 0


def cmd_eval(args) -> int:
    from emts.cli import print_result
    from emts.experts.encoder import load_encoder
    from emts.experts.train import EncoderTrainConfig, evaluate_encoder, load_windows, resolve_decoder

    import torch

    from emts.utils.torchsetup import setup_torch
    setup_torch(args.threads)
    ens = load_encoder(args.path)
    meta = ens.metadata[0]
    tc = meta.get("train_config", {})
    cfg = EncoderTrainConfig(val_share=1.0 if args.all else tc.get("val_share", 0.2), val_stride=tc.get("val_stride", 3),
                             stride=1000, oracle_starts=args.oracle_starts, oracle_steps=args.oracle_steps)
    decoder = resolve_decoder(args.decoder)
    _, val, info = load_windows(args.data, decoder.horizon, cfg, require_train=False)
    if len(val) == 0:
        from emts.errors import UserError

        raise UserError("no validation windows in these datasets; pass --all to evaluate on every episode")
    mean_window = torch.tensor(meta["metrics"]["mean_window"]) if "metrics" in meta else None
    bank = ens.bank
    m = evaluate_encoder(bank, decoder, None, val, cfg, mean_window=mean_window)
    m.pop("mean_window", None)
    out = {"encoder": str(args.path), "expert": ens.names[0], "data": info["datasets"], "split": "all" if args.all else "validation",
           **m, "sigma": [round(s, 4) for s in m["sigma"]]}
    print_result(out, args.json, ["encoder", "expert", "split", "val_windows", "val_mse", "oracle_mse", "repeat_first_mse",
                                   "mean_action_mse", "val_mse_throttle", "val_mse_steer", "sigma"])
    return 0


def cmd_plot(args) -> int:
    from emts.experts.plots import make_plots

    result = make_plots(args.out, args.data, args.encoders, args.decoder, episodes_per_dataset=args.episodes,
                        seed=args.seed)
    from emts.cli import print_result

    print_result(result, args.json, [k for k, v in result.items() if not isinstance(v, (dict, list))])
    return 0


def register(sub) -> None:
    from emts.config import add_config_args
    from emts.envs.config import EnvConfig

    p = sub.add_parser("experts", help="expert demonstrations and expert intention encoders",
                       description="Record expert demonstrations, train and inspect expert intention encoders.")
    es = p.add_subparsers(dest="experts_command", metavar="SUBCOMMAND")
    es.required = True

    c = es.add_parser("collect", help="record an expert's demonstrations (training seeds), resumable",
                      description="One npz per episode in DIR/episodes/, manifest DIR/dataset.json. Rerunning skips "
                                  "episodes already recorded and re-records unreadable ones.")
    c.add_argument("--expert", required=True, help="a built-in driver, e.g. expert-normal, expert-aggressive, expert-ppo")
    c.add_argument("--scenario", required=True, help="highway, roundabout or intersection")
    c.add_argument("--episodes", type=int, required=True, help="episodes: seeds SEED .. SEED+EPISODES-1")
    c.add_argument("--seed", type=int, default=0, help="first training seed")
    c.add_argument("--out", required=True, help="dataset directory")
    c.add_argument("--workers", type=int, default=1, help="parallel worker processes")
    c.add_argument("--learner", default=None, metavar="ENCODER",
                   help="mixed control (DAgger): this intention encoder (checkpoint or shipped expert name) drives, "
                        "the expert takes over now and then; only the expert's windows train")
    c.add_argument("--expert-share", type=float, default=0.5,
                   help="mixed control: chance that the expert takes over at each learner decision")
    c.add_argument("--takeover-steps", type=int, default=20, help="mixed control: steps the expert drives once it takes over")
    c.add_argument("--intervene-below", type=float, default=None, metavar="THROTTLE",
                   help="mixed control: the expert also takes over at once whenever its throttle is below THROTTLE "
                        "(it brakes) and the learner's next action's is not (HG-DAgger-style intervention)")
    c.add_argument("--action-noise", default=None, metavar="THROTTLE,STEER",
                   help="noise injection (DART): the expert drives with AR(1) Gaussian noise of these standard "
                        "deviations on its executed actions; its own actions are the labels")
    c.add_argument("--noise-corr", type=float, default=0.9,
                   help="noise injection: the noise's correlation from one 0.1 s step to the next")
    c.add_argument("--format", choices=("npz", "minari"), default="npz",
                   help="minari: also write the dataset as a Minari dataset under DIR/minari/ (emts experts export; "
                        "a rerun replaces that copy)")
    add_config_args(c, EnvConfig, prefix="env.")
    c.set_defaults(func=cmd_collect)

    x = es.add_parser("export", help="write an npz dataset as a Minari dataset (with best-fit latents in its infos)",
                      description="Writes OUT/emts/<scenario>-<expert>-v0/data/ (HDF5, lossless); OUT is a Minari "
                                  "datasets root: MINARI_DATASETS_PATH=OUT, minari.load_dataset(ID).")
    x.add_argument("data", metavar="DIR", help="an npz dataset directory (emts experts collect)")
    x.add_argument("--out", required=True, help="Minari datasets root to write into")
    x.add_argument("--dataset-id", default=None, help="Minari dataset id (default emts/<scenario>-<expert>-v0)")
    x.add_argument("--decoder", default=None, help="skill VAE checkpoint for the best-fit latents (default: the shipped one)")
    x.set_defaults(func=cmd_export)

    s = es.add_parser("summary", help="outcomes and driving-style metrics of datasets (validates every file)")
    s.add_argument("dirs", nargs="+", metavar="DIR")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_summary)

    t = es.add_parser("train", help="train one expert's intention encoder against the frozen skill decoder")
    t.add_argument("--data", action="append", required=True, metavar="DIR", help="a dataset of the expert (repeatable)")
    t.add_argument("--out", required=True, help="checkpoint path (.safetensors); logs beside it")
    t.add_argument("--decoder", default=None, help="skill VAE checkpoint (default: the shipped one)")
    from emts.experts.train import EncoderTrainConfig

    add_config_args(t, EncoderTrainConfig, prefix="train.")
    t.set_defaults(func=cmd_train)

    e = es.add_parser("eval", help="action MSE of an encoder vs the best latent and constant baselines")
    e.add_argument("path", help="encoder checkpoint")
    e.add_argument("--data", action="append", required=True, metavar="DIR")
    e.add_argument("--all", action="store_true", help="use every episode (default: the validation split of training)")
    e.add_argument("--decoder", default=None)
    e.add_argument("--oracle-starts", type=int, default=4)
    e.add_argument("--oracle-steps", type=int, default=150)
    e.add_argument("--threads", type=int, default=1)
    e.add_argument("--json", action="store_true")
    e.set_defaults(func=cmd_eval)

    pl = es.add_parser("plot", help="latent-space and bird's-eye-view figures, latent separability")
    pl.add_argument("--out", required=True, help="output directory")
    pl.add_argument("--data", action="append", required=True, metavar="DIR", help="datasets (validation episodes are used)")
    pl.add_argument("--encoders", nargs="+", default=None, help="encoder checkpoints (default: the shipped three)")
    pl.add_argument("--decoder", default=None)
    pl.add_argument("--episodes", type=int, default=6, help="validation episodes per dataset")
    pl.add_argument("--seed", type=int, default=0)
    pl.add_argument("--json", action="store_true")
    pl.set_defaults(func=cmd_plot)
