"""``emts demo``: the project's main job on its embedded default (what ``make run`` runs)."""

from __future__ import annotations

from pathlib import Path


def cmd_demo(args) -> int:
    from emts.evaluation.cli import cmd_report

    args.policies = ["idm", "ppo-expert", "constant"]
    args.episodes = args.episodes
    args.seed = 0
    return cmd_report(args)


def register(sub) -> None:
    p = sub.add_parser("demo", help="the main job on its embedded default (what `make run` runs)")
    p.add_argument("--out", default="runs/demo", help="output directory")
    p.add_argument("--episodes", type=int, default=4, help="episodes per scenario and driver")
    p.add_argument("--workers", type=int, default=2, help="parallel MetaDrive worker processes")
    p.set_defaults(func=cmd_demo)
