"""``emts train`` and ``emts bench plan`` / ``emts bench selfplay`` / ``emts bench train``."""

from __future__ import annotations

import argparse
import sys

from emts.errors import UserError

BACKENDS = ("process", "ray", "serial")

_SECTIONS = ("env", "toy", "network", "search", "experts", "skills", "temperature", "targets", "learner", "replay",
             "selfplay", "ray", "eval", "checkpoint", "log", "imitation")


def _add_section_flags(p: argparse.ArgumentParser) -> None:
    import dataclasses

    from emts.config import add_config_args
    from emts.training.config import TrainConfig

    for f in dataclasses.fields(TrainConfig):
        if f.name in _SECTIONS:
            add_config_args(p, f.default_factory, prefix=f"{f.name}.", config_flag=False)


class _LazyFlagsParser(argparse.ArgumentParser):
    """The ``train`` parser: its ~150 config flags need the config classes (which import torch),
    so they are added when ``train`` is actually parsed, keeping ``emts --help`` fast."""

    _flags_added = False

    def parse_known_args(self, args=None, namespace=None):
        if not self._flags_added:
            self._flags_added = True
            _add_section_flags(self)
        return super().parse_known_args(args, namespace)


def load_train_config(args, *, algo: str | None = None, scenario: str | None = None):
    """TrainConfig = defaults < algo/scenario preset < --config YAML (after its base) < flags."""
    from emts.config import _set_nested, from_dict, overrides_from_args, parse_override
    from emts.training.config import TrainConfig
    from emts.training.names import ALGOS, TRAIN_SCENARIOS
    from emts.training.presets import read_config_file, with_presets

    yaml_data = read_config_file(args.config_file) if getattr(args, "config_file", None) else {}
    algo = algo or getattr(args, "algo", None) or yaml_data.get("algo", "emts")
    scenario = scenario or getattr(args, "scenario", None) or yaml_data.get("scenario", "highway")
    if algo not in ALGOS:
        raise UserError(f"unknown algo {algo!r}; choose one of: {', '.join(ALGOS)}")
    if scenario not in TRAIN_SCENARIOS:
        raise UserError(f"unknown scenario {scenario!r}; choose one of: {', '.join(TRAIN_SCENARIOS)}")
    data = with_presets(yaml_data, algo, scenario)
    for o in overrides_from_args(args, ""):
        _set_nested(data, *parse_override(o))
    for key, attr in (("env_steps", "env_steps"), ("seed", "seed"), ("threads", "threads"), ("backend", "backend"),
                      ("conv_bf16", "conv_bf16")):
        if getattr(args, attr, None) is not None:
            data[key] = getattr(args, attr)
    return from_dict(TrainConfig, data)


def cmd_train(args) -> int:
    from pathlib import Path

    if args.resume:
        extra = [k for k in vars(args) if k.startswith("cfg::") and not k.startswith(("cfg::log.", "cfg::ray."))] + [
            n for n in ("algo", "scenario", "config_file", "seed", "threads", "conv_bf16") if getattr(args, n, None) is not None]
        if extra or args.out:
            raise UserError("--resume continues a run with its own config; only --env-steps, --log.*, --backend and "
                            "--ray.* may be given with it")
        from emts.config import overrides_from_args, parse_override
        from emts.training.trainer import resume

        log = dict(parse_override(o) for o in overrides_from_args(args, "log."))
        backend = {"backend": args.backend, "ray": dict(parse_override(o) for o in overrides_from_args(args, "ray."))}
        res = resume(args.resume, args.env_steps, log, backend)
    else:
        cfg = load_train_config(args)
        out = Path(args.out) if args.out else Path("runs") / f"{cfg.algo}_{cfg.scenario}_seed{cfg.seed}"
        from emts.training.trainer import train

        res = train(cfg, out)
    last = res.evals[-1] if res.evals else {}
    sys.stdout.write(f"trained {res.counters.env_steps} env steps, {res.counters.learner_steps} learner steps; "
                     f"last evaluation: success {last.get('success_rate', float('nan')):.2f}, "
                     f"completion {last.get('completion_rate', float('nan')):.2f}, "
                     f"return {last.get('mean_return', float('nan')):.1f}; run in {res.run_dir}\n")
    return 0


def register(sub) -> None:
    from emts.training.names import ALGOS, TRAIN_SCENARIOS

    p = sub.add_parser("train", help="train EMTS or a baseline (self-play + learner), or resume a run",
                       description="Train with self-play in worker processes; evaluate greedily on held-out seeds; "
                                   "checkpoint; resume with --resume DIR.")
    p.add_argument("--algo", choices=ALGOS, default=None, help="algorithm (default: emts)")
    p.add_argument("--scenario", choices=TRAIN_SCENARIOS, default=None, help="highway, roundabout, intersection or toy")
    p.add_argument("--env-steps", dest="env_steps", type=int, default=None, help="environment steps to train for")
    p.add_argument("--out", default=None, help="run directory (default runs/ALGO_SCENARIO_seedS)")
    p.add_argument("--seed", type=int, default=None, help="run seed")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default 1)")
    p.add_argument("--conv-bf16", dest="conv_bf16", choices=("auto", "on", "off"), default=None,
                   help="bfloat16 convolutions in the representation (default auto: on where the CPU runs bf16 natively)")
    p.add_argument("--backend", choices=BACKENDS, default=None,
                   help="self-play beside the learner: process (default; actor processes), ray (Ray actors; "
                        "--ray.address, --ray.actors), serial (one process, in turn; the baseline)")
    p.add_argument("--resume", metavar="DIR", default=None, help="continue the run in DIR from its last checkpoint")
    p.add_argument("--config", dest="config_file", default=None, metavar="YAML", help="YAML config (see configs/)")
    p.__class__ = _LazyFlagsParser  # the --section.key flags are added on first parse
    p.set_defaults(func=cmd_train)


# -- benchmarks ----------------------------------------------------------------------------------


def cmd_bench_plan(args) -> int:
    from emts.cli import print_result
    from emts.training.bench import bench_plan

    cfg = load_train_config(args, scenario=args.scenario)
    from emts.config import replace

    cfg = replace(cfg, search=replace(cfg.search, num_simulations=args.simulations, num_samples=args.samples,
                                      root_selection=args.root_selection, max_considered=args.max_considered))
    res = bench_plan(cfg, args.batch, args.repeats, checkpoint=args.checkpoint, rounds=args.rounds)
    print_result(res, args.json)
    return 0


def cmd_bench_selfplay(args) -> int:
    from emts.cli import print_result
    from emts.config import replace
    from emts.training.bench import bench_selfplay

    cfg = load_train_config(args, scenario=args.scenario)
    from emts.training.scenarios import scenario_of

    if scenario_of(cfg).in_process:
        raise UserError("bench selfplay compares with bare MetaDrive; choose highway, roundabout or intersection")
    cfg = replace(cfg, selfplay=replace(cfg.selfplay, workers=args.workers, groups=args.groups),
                  search=replace(cfg.search, num_simulations=args.simulations, num_samples=args.samples))
    print_result(bench_selfplay(cfg, args.steps, args.rounds), args.json)
    return 0


def cmd_bench_eval(args) -> int:
    from emts.cli import print_result
    from emts.training.bench import bench_eval
    from emts.training.scenarios import scenario_of

    settings = []
    for item in args.settings:
        w, sep, g = item.partition("x")
        if not (sep and w.isdigit() and g.isdigit() and int(w) >= 1 and int(g) >= 1):
            raise UserError(f"--settings {item!r}: expected WORKERSxGROUPS, e.g. 2x1 4x2")
        settings.append((int(w), int(g)))
    if args.episodes < 1 or args.rounds < 1:
        raise UserError("--episodes and --rounds must be at least 1")
    cfg = load_train_config(args)
    if scenario_of(cfg).in_process:
        raise UserError("bench eval times MetaDrive worker processes; choose highway, roundabout or intersection")
    print_result(bench_eval(cfg, settings, args.episodes, args.rounds, args.checkpoint), args.json)
    return 0


def cmd_bench_train(args) -> int:
    from emts.cli import print_result
    from emts.training.bench import bench_train

    if args.steps < 1:
        raise UserError("--steps must be at least 1")
    cfg = load_train_config(args)
    print_result(bench_train(cfg, args.steps), args.json)
    return 0


def register_bench(bench) -> None:
    from emts.training.names import ALGOS

    p = bench.add_parser("plan", help="time one planning decision with the real network (median ms, root-sims/s)")
    p.add_argument("--algo", choices=ALGOS, default="emts")
    p.add_argument("--scenario", default="highway")
    p.add_argument("--batch", type=int, default=1, help="roots planned together (B)")
    p.add_argument("--simulations", type=int, default=100)
    p.add_argument("--samples", type=int, default=20)
    p.add_argument("--root-selection", choices=("puct", "gumbel"), default="puct",
                   help="root: pUCT or Gumbel MuZero's sequential halving (--search.root_selection)")
    p.add_argument("--max-considered", type=int, default=16, help="m, the children a Gumbel root considers")
    p.add_argument("--repeats", type=int, default=50, help="timed decisions per round")
    p.add_argument("--rounds", type=int, default=3, help="rounds; the best round median is reported")
    p.add_argument("--checkpoint", default=None, help="use a trained run's network (default: random weights)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_bench_plan, config_file=None)

    p = bench.add_parser("selfplay", help="self-play env steps/s vs bare MetaDrive in the same number of processes")
    p.add_argument("--algo", choices=ALGOS, default="emts")
    p.add_argument("--scenario", default="highway")
    p.add_argument("--workers", type=int, default=4)
    p.add_argument("--groups", type=int, default=2, help="pipelined env groups")
    p.add_argument("--steps", type=int, default=1000, help="env steps per timed segment (after a warm-up round)")
    p.add_argument("--rounds", type=int, default=3, help="alternating bare / self-play segments")
    p.add_argument("--simulations", type=int, default=100)
    p.add_argument("--samples", type=int, default=20)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_bench_selfplay, config_file=None)

    p = bench.add_parser("eval", help="greedy evaluation env steps/s of one network at several "
                                      "(workers, groups) settings, side by side")
    p.add_argument("--config", dest="config_file", default=None, metavar="YAML", help="YAML config (see configs/)")
    p.add_argument("--algo", choices=ALGOS, default=None)
    p.add_argument("--scenario", default=None)
    p.add_argument("--settings", nargs="+", default=["2x1", "4x2"], metavar="WxG",
                   help="evaluation settings WORKERSxGROUPS; ratios are to the first (default: 2x1 4x2)")
    p.add_argument("--episodes", type=int, default=4, help="episodes per timed evaluation (the first eval seeds)")
    p.add_argument("--rounds", type=int, default=2, help="rounds over all settings; medians are reported")
    p.add_argument("--checkpoint", default=None, help="use a trained run's network (default: random weights)")
    p.add_argument("--json", action="store_true")
    p.__class__ = _LazyFlagsParser  # --section.key flags, e.g. --env.protocol paper
    p.set_defaults(func=cmd_bench_eval)

    p = bench.add_parser("train", help="the whole training loop: env steps/s, learner updates, CPU seconds and "
                                       "parallel efficiency after the replay warm-up")
    p.add_argument("--config", dest="config_file", default=None, metavar="YAML", help="YAML config (see configs/)")
    p.add_argument("--algo", choices=ALGOS, default=None)
    p.add_argument("--scenario", default=None)
    p.add_argument("--backend", choices=BACKENDS, default=None, help="process (default), ray or serial")
    p.add_argument("--steps", type=int, default=6000, help="timed env steps (after the warm-up)")
    p.add_argument("--conv-bf16", dest="conv_bf16", choices=("auto", "on", "off"), default=None,
                   help="bfloat16 convolutions in the representation (default auto: on where the CPU runs bf16 natively)")
    p.add_argument("--json", action="store_true")
    p.__class__ = _LazyFlagsParser  # --section.key flags, e.g. --selfplay.workers 2
    p.set_defaults(func=cmd_bench_train)
