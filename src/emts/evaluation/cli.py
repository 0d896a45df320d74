"""``emts evaluate``, ``emts report``, ``emts limits``, ``emts trace`` and ``emts bench env``."""

from __future__ import annotations

import argparse
from pathlib import Path


def load_env_config(args, scenario: str | None = None):
    """EnvConfig from ``--config`` (its ``env`` section, after the file's ``base``), ``--env.*``
    flags and ``--scenario``."""
    from emts.config import from_dict, overrides_from_args, parse_override, _set_nested
    from emts.envs.config import EnvConfig
    from emts.envs.scenarios import check_scenario
    from emts.training.presets import read_config_file

    data = {}
    if getattr(args, "config_file", None):
        data = dict(read_config_file(args.config_file).get("env", {}))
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
                                      "out_of_road_rate", "timeout_rate", "mean_return", "mean_speed_kmh", "stopped_share",
                                      "env_steps", "steps_per_second"])
    return 0


def report_markdown(rows: list[dict], episodes: int, seed: int) -> str:
    """The drivers' table: one row per (scenario, policy), every outcome rate."""
    from emts.experiments.references import policy_label

    lines = ["# Drivers alone", "", f"{episodes} evaluation episodes per row (seed offset {seed}); "
             "the env settings are in run_info.json.", "",
             "| scenario | protocol | maps | driver | success | completion | crash | out of road | timeout | "
             "mean return | km/h |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        lines.append(f"| {r['scenario']} | {r.get('protocol', '')} | {r.get('maps', '')} | {policy_label(r['policy'])} | "
                     f"{r['success_rate']:.2f} | {r['completion_rate']:.2f} | {r['crash_rate']:.2f} | "
                     f"{r['out_of_road_rate']:.2f} | {r['timeout_rate']:.2f} | {r['mean_return']:.1f} | "
                     f"{r['mean_speed_kmh']:.1f} |")
    return "\n".join(lines) + "\n"


def cmd_report(args) -> int:
    """Evaluate drivers on each scenario and write a Markdown + JSON report.

    The report is rewritten after every row, and a rerun with the same episodes, seed and env
    settings keeps the rows it holds and drives only the missing ones (an interrupted report
    resumes; another ``--policies`` adds rows)."""
    import json
    from dataclasses import asdict

    from emts.errors import UserError
    from emts.evaluation.evaluate import EvalRequest, evaluate
    from emts.evaluation.figures import drivers_matrix, references_from_rows
    from emts.experiments.references import maps_label
    from emts.utils.io import atomic_write_json, atomic_write_text
    from emts.utils.run_info import write_run_info

    if args.episodes < 1:
        raise UserError("--episodes must be at least 1")
    out = Path(args.out)
    configs = {s: load_env_config(args, s) for s in args.scenarios}
    settings = {"episodes": args.episodes, "seed": args.seed,  # as JSON reads it back, to compare with a rerun
                "env": json.loads(json.dumps({s: asdict(c) for s, c in configs.items()}, default=str))}
    rows: list[dict] = []
    envs = dict(settings["env"])  # per scenario: the settings its rows were driven with
    if (out / "report.json").is_file():
        try:
            old = json.loads((out / "report.json").read_text())
        except (OSError, ValueError) as exc:
            raise UserError(f"{out / 'report.json'}: not a report ({exc}); move it away to start again") from None
        if not isinstance(old, dict) or "rows" not in old:
            raise UserError(f"{out / 'report.json'}: written by an older emts; move it away to start again")
        if old.get("episodes") == args.episodes and old.get("seed") == args.seed:
            old_envs = old.get("env", {})
            # keep rows of other scenarios as they are, and rows of these scenarios driven with the same settings
            rows = [r for r in old["rows"] if r["scenario"] not in envs or old_envs.get(r["scenario"]) == envs[r["scenario"]]]
            envs = {**{r["scenario"]: old_envs[r["scenario"]] for r in rows if r["scenario"] in old_envs}, **envs}
    done = {(r["scenario"], r["policy"]) for r in rows}

    def save() -> None:
        atomic_write_json(out / "report.json", {**settings, "env": envs, "rows": rows})
        atomic_write_text(out / "report.md", report_markdown(rows, args.episodes, args.seed))
        atomic_write_text(out / "drivers.md", drivers_matrix(references_from_rows(rows, str(out / "report.json"))) + "\n")

    for scenario, cfg in configs.items():
        for policy in args.policies:
            if (scenario, policy) in done:
                continue
            summary, _ = evaluate(EvalRequest(cfg, policy, args.episodes, args.seed, args.workers))
            rows.append({**summary, "scenario": scenario, "policy": policy, "protocol": cfg.protocol,
                         "maps": maps_label(cfg)})
            done.add((scenario, policy))
            save()
    save()
    write_run_info(out, None, args.seed, policies=sorted({r["policy"] for r in rows}), episodes=args.episodes, env=envs)
    print(report_markdown(rows, args.episodes, args.seed), end="")
    print(f"\nwrote {out / 'report.md'}")
    return 0


def cmd_limits(args) -> int:
    """Drive the held-out seeds without a time limit; report success under each candidate limit."""
    from dataclasses import replace

    from emts.cli import print_result
    from emts.errors import UserError
    from emts.evaluation.evaluate import EvalRequest, evaluate
    from emts.evaluation.limits import limit_table, markdown
    from emts.utils.io import atomic_write_json, atomic_write_text

    if args.episodes < 1:
        raise UserError("--episodes must be at least 1")
    if args.max_steps < 10:
        raise UserError("--max-steps must be at least 10 (it stands for 'no time limit'; the default is 3000)")
    if not args.kmh or min(args.kmh) <= 0:
        raise UserError("--kmh takes one or more positive speeds, e.g. --kmh 15 20 25")
    cfg = replace(load_env_config(args, args.scenario), time_limit=args.max_steps)
    from emts.evaluation.agents import make_agent

    for policy in args.policies:  # a bad spec fails here, before hours of driving the others
        make_agent(policy)
    results = {}
    for policy in args.policies:
        _, results[policy] = evaluate(EvalRequest(cfg, policy, args.episodes, args.seed, args.workers))
    table = limit_table(results, cfg, args.kmh)
    md = markdown(table, args.kmh)
    if args.out:
        from emts.utils.run_info import write_run_info

        out = Path(args.out)
        atomic_write_json(out / "limits.json", {"scenario": cfg.scenario, "max_steps": args.max_steps, "table": table,
                                                "episodes": {p: [r._asdict() for r in rs] for p, rs in results.items()}})
        atomic_write_text(out / "limits.md", md + "\n")
        write_run_info(out, cfg, args.seed, policies=args.policies, episodes=args.episodes)
    if args.json:
        print_result({"scenario": cfg.scenario, "episodes": args.episodes, "table": table}, True)
    else:
        print(f"success rate at each limit (route / mean speed), {args.episodes} held-out episodes on {cfg.scenario}:")
        print(md)
    return 0


def cmd_trace(args) -> int:
    """Drive held-out seeds in this process and print how each episode went, decision by decision."""
    import json

    from emts.envs.scenarios import make_env
    from emts.errors import UserError
    from emts.evaluation.agents import make_agent
    from emts.evaluation.evaluate import eval_seeds
    from emts.evaluation.trace import summarize_traces, trace_episode
    from emts.utils.io import atomic_write_json

    if args.episodes < 1:
        raise UserError("--episodes must be at least 1")
    cfg = load_env_config(args, args.scenario)
    agent = make_agent(args.policy, tuple(args.agent or ()))
    env = make_env(cfg.scenario, config=cfg)
    episodes = []
    try:
        for seed in eval_seeds(cfg, args.episodes, args.seed):
            ep = trace_episode(env, agent, seed)
            episodes.append(ep)
            if not args.json:
                steps = " ".join(f"{d['speed_kmh']:.0f}/{'-' if d['front_gap_m'] is None else round(d['front_gap_m'])}"
                                 f"/{d['throttle']:+.1f}" for d in ep["decisions"])
                print(f"seed {seed}: {ep['end']} at completion {ep['route_completion']:.2f}, "
                      f"stall {ep['stall_share']:.2f}{', near: ' + str(ep['crash_neighbours']) if ep['end'] == 'crash' else ''}")
                print(f"  km/h / front gap m / throttle: {steps}")
    finally:
        env.close()
    summary = summarize_traces(episodes)
    if args.out:
        atomic_write_json(Path(args.out) / "trace.json", {"policy": args.policy, "summary": summary, "episodes": episodes})
    print(json.dumps(summary, sort_keys=True) if args.json else f"summary: {json.dumps(summary, sort_keys=True)}")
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

    p = sub.add_parser("report", help="drivers alone on each scenario: a Markdown + JSON table (resumable)")
    p.add_argument("--policies", nargs="+", default=["expert-normal", "expert-aggressive", "expert-cruise", "follower"])
    p.add_argument("--scenarios", nargs="+", default=["highway", "roundabout", "intersection"],
                   help="scenarios, in order (default all three)")
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", default="runs/report")
    _add_env_flags(p)
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("limits", help="success of drivers under candidate time limits (calibrates the passing limit)",
                       description="Drive held-out seeds with no effective time limit and report, for each minimum "
                                   "mean speed in --kmh, the share of episodes that would have succeeded under it.")
    p.add_argument("--scenario", required=True, help="highway, roundabout or intersection")
    p.add_argument("--policies", nargs="+", default=["idm", "expert-cruise", "expert-normal", "expert-aggressive"],
                   help="built-in drivers, encoder:PATH or trained runs")
    p.add_argument("--kmh", nargs="+", type=float, default=[15.0, 18.0, 20.0, 22.0, 25.0],
                   help="candidate minimum mean speeds over the route [km/h]")
    p.add_argument("--episodes", type=int, default=24, help="episodes (held-out seeds) per policy")
    p.add_argument("--max-steps", type=int, default=3000, help="the effective no-limit cap [steps of 0.1 s]")
    p.add_argument("--seed", type=int, default=0, help="offset into the held-out seed range")
    p.add_argument("--workers", type=int, default=2, help="parallel worker processes")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--out", default=None, help="directory for limits.json, limits.md and run_info.json")
    _add_env_flags(p)
    p.set_defaults(func=cmd_limits)

    p = sub.add_parser("trace", help="how a policy drives: speed, gap ahead and throttle per decision; stalls; crashes",
                       description="Drive held-out seeds in this process and print each episode decision by decision: "
                                   "speed, the gap to the car ahead in the lane, the throttle; the share of stalls "
                                   "(standing with a free road) and the cars next to a crash.")
    p.add_argument("--scenario", required=True, help="highway, roundabout or intersection")
    p.add_argument("--policy", required=True, help="a built-in driver, encoder:PATH, or a run dir/checkpoint")
    p.add_argument("--episodes", type=int, default=8, help="episodes (held-out seeds)")
    p.add_argument("--seed", type=int, default=0, help="offset into the held-out seed range")
    p.add_argument("--agent", action="append", metavar="SECTION.KEY=VALUE",
                   help="change a trained run's search or expert setting (as in emts evaluate; repeatable)")
    p.add_argument("--json", action="store_true", help="print only the summary, as one JSON object")
    p.add_argument("--out", default=None, help="directory for trace.json (every decision of every episode)")
    _add_env_flags(p)
    p.set_defaults(func=cmd_trace)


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
