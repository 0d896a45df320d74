"""``emts evaluate``, ``emts report`` and ``emts bench env``."""

from __future__ import annotations

import argparse
from pathlib import Path


def load_env_config(args, scenario: str | None = None):
    """EnvConfig from ``--config`` (its ``env`` section), ``--env.*`` flags and ``--scenario``."""
    from emts.config import from_dict, overrides_from_args, parse_override, read_yaml, _set_nested
    from emts.envs.config import EnvConfig
    from emts.envs.scenarios import check_scenario

    data = {}
    if getattr(args, "config_file", None):
        data = dict(read_yaml(args.config_file).get("env", {}))
    for o in overrides_from_args(args, "env."):
        _set_nested(data, *parse_override(o))
    if scenario is not None:
        data["scenario"] = check_scenario(scenario)
    return from_dict(EnvConfig, data, "env.")


def _add_env_flags(p: argparse.ArgumentParser) -> None:
    from emts.config import add_config_args
    from emts.envs.config import EnvConfig

    add_config_args(p, EnvConfig, prefix="env.")


def cmd_evaluate(args) -> int:
    from emts.cli import print_result
    from emts.errors import UserError
    from emts.evaluation.evaluate import EvalRequest, evaluate
    from emts.utils.io import atomic_write_json

    if args.episodes < 1:
        raise UserError("--episodes must be at least 1")
    cfg = load_env_config(args, args.scenario)
    summary, results = evaluate(EvalRequest(cfg, args.policy, args.episodes, args.seed, args.workers,
                                            tuple(args.agent or ())))
    if args.out:
        from emts.utils.run_info import write_run_info

        out = Path(args.out)
        atomic_write_json(out / "evaluation.json", {"summary": summary, "episodes": [r._asdict() for r in results]})
        write_run_info(out, cfg, args.seed, policy=args.policy)
    print_result(summary, args.json, ["scenario", "policy", "episodes", "success_rate", "completion_rate", "crash_rate",
                                      "out_of_road_rate", "timeout_rate", "mean_return", "mean_speed_kmh",
                                      "env_steps", "steps_per_second"])
    return 0


def cmd_report(args) -> int:
    """Evaluate the built-in drivers on every scenario and write a Markdown + JSON report."""
    from emts.envs.config import SCENARIOS
    from emts.evaluation.evaluate import EvalRequest, evaluate
    from emts.utils.io import atomic_write_json, atomic_write_text
    from emts.utils.run_info import write_run_info

    out = Path(args.out)
    rows = []
    for scenario in SCENARIOS:
        cfg = load_env_config(args, scenario)
        for policy in args.policies:
            summary, _ = evaluate(EvalRequest(cfg, policy, args.episodes, args.seed, args.workers))
            rows.append(summary)
    lines = ["# Built-in drivers", "", f"{args.episodes} held-out episodes per cell, seed {args.seed}.", "",
             "| scenario | policy | success | completion | crash | out of road | timeout | mean return | km/h |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        lines.append(f"| {r['scenario']} | {r['policy']} | {r['success_rate']:.2f} | {r['completion_rate']:.2f} | "
                     f"{r['crash_rate']:.2f} | {r['out_of_road_rate']:.2f} | {r['timeout_rate']:.2f} | "
                     f"{r['mean_return']:.1f} | {r['mean_speed_kmh']:.1f} |")
    atomic_write_text(out / "report.md", "\n".join(lines) + "\n")
    atomic_write_json(out / "report.json", rows)
    write_run_info(out, None, args.seed, policies=args.policies, episodes=args.episodes)
    print("\n".join(lines))
    print(f"\nwrote {out / 'report.md'}")
    return 0


def cmd_bench_env(args) -> int:
    from emts.cli import print_result
    from emts.evaluation.bench_env import bench_env

    cfg = load_env_config(args, args.scenario)
    result = bench_env(cfg, args.steps, args.workers, args.seed, horizon=args.skill_horizon)
    print_result(result, args.json)
    return 0


def register(sub) -> None:
    p = sub.add_parser("evaluate", help="evaluate a policy on held-out seeds of a scenario",
                       description="Evaluate a built-in driver, an expert encoder (encoder:PATH) or a trained run.")
    p.add_argument("--scenario", required=True, help="highway, roundabout or intersection")
    p.add_argument("--policy", required=True, help="idm, ppo-expert, random, constant, encoder:PATH, or a run dir/checkpoint")
    p.add_argument("--episodes", type=int, default=20, help="episodes (held-out seeds)")
    p.add_argument("--seed", type=int, default=0, help="offset into the held-out seed range")
    p.add_argument("--workers", type=int, default=1, help="parallel worker processes")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--out", default=None, help="directory for evaluation.json and run_info.json")
    p.add_argument("--agent", action="append", metavar="SECTION.KEY=VALUE",
                   help="change a trained run's search or expert setting for this evaluation, e.g. "
                        "search.num_simulations=1 or experts.prior_correction=sampled_muzero (repeatable)")
    _add_env_flags(p)
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("report", help="evaluate the built-in drivers on all three scenarios, write a report")
    p.add_argument("--policies", nargs="+", default=["idm", "ppo-expert", "constant"])
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", default="runs/report")
    _add_env_flags(p)
    p.set_defaults(func=cmd_report)


def register_bench(bench) -> None:
    p = bench.add_parser("env", help="emts env vs bare MetaDrive (same observation), side by side")
    p.add_argument("--scenario", default="highway")
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--workers", type=int, default=1, help="also measure the parallel interface with N workers")
    p.add_argument("--skill-horizon", type=int, default=1, help="send T-step skills to the workers (1: single steps)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true")
    _add_env_flags(p)
    p.set_defaults(func=cmd_bench_env)
