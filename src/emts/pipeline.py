"""``emts demo``: the project's main job on its embedded default (what ``make run`` runs).

A short but real EMTS training on the MetaDrive highway (shipped skill decoder and expert
encoders, ``configs/demo.yaml``), then a greedy evaluation on held-out seeds, a learning-curve
PNG and a Markdown report in ``--out``. ``--drivers`` instead evaluates the built-in drivers
on the three scenarios (a few minutes).
"""

from __future__ import annotations


def cmd_demo(args) -> int:
    if args.drivers:
        from emts.envs.config import SCENARIOS
        from emts.evaluation.cli import cmd_report

        args.policies = ["idm", "ppo-expert", "expert-aggressive", "constant"]
        args.scenarios, args.seed = list(SCENARIOS), 0
        return cmd_report(args)
    from emts.training.demo import run_demo

    overrides = {"env_steps": args.env_steps} if args.env_steps else {}
    run_demo(args.out, args.config, **overrides)
    return 0


def register(sub) -> None:
    p = sub.add_parser("demo", help="the main job on its embedded default (what `make run` runs)")
    p.add_argument("--out", default="runs/demo", help="output directory")
    p.add_argument("--config", default=None, help="training config (default: configs/demo.yaml)")
    p.add_argument("--env-steps", type=int, default=None, help="override the training budget")
    p.add_argument("--drivers", action="store_true", help="evaluate the built-in drivers on all scenarios instead")
    p.add_argument("--episodes", type=int, default=4, help="with --drivers: episodes per scenario and driver")
    p.add_argument("--workers", type=int, default=2, help="with --drivers: parallel MetaDrive worker processes")
    p.set_defaults(func=cmd_demo)
