"""``emts experiment run | status | ship``: a grid of training runs from one grid file."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from emts.errors import UserError


def _layout(args, grid):
    from emts.experiments.state import Layout

    return Layout(Path(args.results) if args.results else Path("results") / grid.name,
                  Path(args.runs) if args.runs else Path("runs") / grid.name)


def cmd_run(args) -> int:
    import time

    from emts.experiments.grid import load_grid
    from emts.experiments.runner import Runner

    if args.max_hours is not None and not args.max_hours > 0:
        raise UserError(f"--max-hours must be > 0, got {args.max_hours}")
    grid = load_grid(args.grid)
    cells = grid.select(args.cells)
    deadline = time.time() + 3600.0 * args.max_hours if args.max_hours is not None else None
    outcomes = Runner(grid, _layout(args, grid), deadline, grace_s=args.grace_s,
                      start_partial=args.start_partial, rerun_changed=args.rerun_changed,
                      retrain_lost=args.retrain_lost).run(cells)
    counts: dict[str, int] = {}
    for o in outcomes:
        counts[o.outcome] = counts.get(o.outcome, 0) + 1
    sys.stdout.write(f"grid {grid.name}: " + ", ".join(f"{n} {k}" for k, n in sorted(counts.items())) + "\n")
    return 1 if counts.get("failed") or counts.get("blocked") else 0


def cmd_status(args) -> int:
    import json

    from emts.experiments.grid import config_json, load_grid, train_config
    from emts.experiments.state import cell_state

    grid = load_grid(args.grid)
    layout = _layout(args, grid)
    states = [cell_state(c, layout, config_json(train_config(c))) for c in grid.select(args.cells)]
    if args.json:
        from emts.experiments.state import final_summaries

        cells = [{**s.to_json(layout), "final_evaluations": final_summaries(layout, s.cell, grid.final_evaluations)}
                 for s in states]
        sys.stdout.write(json.dumps({"grid": grid.name, "results": str(layout.results), "runs": str(layout.runs),
                                     "cells": cells}, sort_keys=True) + "\n")
        return 0
    width = max(len(s.cell.id) for s in states)
    for s in states:
        ev = s.last_eval
        last = (f"success {float(ev['success_rate']):.2f}, completion {float(ev['completion_rate']):.2f} at "
                f"{int(ev['env_steps'])}" if ev and "success_rate" in ev else "-")
        note = f"  (grid settings changed: {', '.join(s.config_changed)})" if s.config_changed else ""
        sys.stdout.write(f"{s.cell.id:<{width}}  {s.state:<7}  {s.env_steps:>8} / {s.cell.env_steps:<8}  "
                         f"last evaluation: {last}{note}\n")
    done = sum(s.state == "done" for s in states)
    sys.stdout.write(f"{done} of {len(states)} cells done (results in {layout.results})\n")
    return 0


def cmd_ship(args) -> int:
    from emts.cli import print_result
    from emts.experiments.grid import load_grid
    from emts.experiments.ship import ship_agent

    grid = load_grid(args.grid)
    layout = _layout(args, grid)
    scenarios = [args.scenario] if args.scenario else list(grid.scenarios)
    for s in scenarios:
        print_result(ship_agent(grid, layout, s, args.algo, Path(args.out) if args.out else None, args.replace),
                     args.json)
    return 0


def cmd_references(args) -> int:
    from emts.experiments.grid import load_grid
    from emts.experiments.references import default_policies, write_references

    grid = load_grid(args.grid)
    layout = _layout(args, grid)
    scenarios = [args.scenario] if args.scenario else [s for s in grid.scenarios if s != "toy"]
    for s in scenarios:
        out = write_references(grid, layout, s, args.policies or default_policies(grid, s), args.workers,
                               finals=not args.no_finals, redo=args.redo)
        sys.stdout.write(f"wrote {out}\n")
    return 0


def _common(p) -> None:
    p.add_argument("grid", metavar="GRID.yaml", help="the grid file (e.g. configs/experiments/paper.yaml)")
    p.add_argument("--results", default=None, metavar="DIR", help="committed results (default results/<grid name>)")
    p.add_argument("--runs", default=None, metavar="DIR", help="run directories: checkpoints, replay "
                   "(default runs/<grid name>)")


def register(sub) -> None:
    p = sub.add_parser("experiment", help="run a grid of algorithms x scenarios x seeds; show its status; ship agents",
                       description="An experiment is a grid file (docs/experiments.md): cells are trained one "
                                   "`emts train` process at a time and their curves exported to results/<grid>/.")
    esub = p.add_subparsers(dest="experiment_command", metavar="ACTION")
    esub.required = True
    r = esub.add_parser("run", help="train the unfinished cells (resume partial ones, skip finished ones)")
    _common(r)
    r.add_argument("--cells", default=None, metavar="PATTERN",
                   help="only cells whose id scenario/algo/seedK matches (shell patterns, comma-separated), "
                        "e.g. 'highway/*' or '*/emts/seed0'")
    r.add_argument("--max-hours", dest="max_hours", type=float, default=None, metavar="H",
                   help="stop cleanly after H hours (the running cell checkpoints and resumes next time)")
    r.add_argument("--start-partial", dest="start_partial", action="store_true",
                   help="start a missing cell even when its hours_per_cell exceed the time left: it stops partial "
                        "and resumes next time, so its checkpoints under --runs must survive until then")
    r.add_argument("--rerun-changed", dest="rerun_changed", action="store_true",
                   help="train again from 0 the cells (done ones included) whose committed run the grid now "
                        "configures differently (status: config_changed); their committed files move to "
                        "superseded/<k>/ and their run directory to SEED.superseded<k>")
    r.add_argument("--retrain-lost", dest="retrain_lost", action="store_true",
                   help="train again from 0 the selected done cells whose checkpoints are not on this machine "
                        "(runs/ was replaced), so that a grid which continues them can; their committed files "
                        "move to superseded/<k>/")
    r.add_argument("--grace-s", dest="grace_s", type=float, default=600.0, help=argparse.SUPPRESS)  # tests: seconds between SIGTERM and SIGKILL
    r.set_defaults(func=cmd_run)
    s = esub.add_parser("status", help="every cell: done / partial / missing, env steps, last evaluation")
    _common(s)
    s.add_argument("--cells", default=None, metavar="PATTERN", help="only these cells (as for run)")
    s.add_argument("--json", action="store_true", help='one JSON object: {"cells": [{"algo", "scenario", "seed", '
                   '"state", "env_steps", "last_eval", ...}]}')
    s.set_defaults(func=cmd_status)
    h = esub.add_parser("ship", help="copy the best network of a scenario into src/emts/assets/agents/ "
                        "(for --policy pretrained:SCENARIO)")
    _common(h)
    h.add_argument("--scenario", default=None, help="one scenario (default: every scenario of the grid)")
    h.add_argument("--algo", default="emts", help="whose network (default emts)")
    h.add_argument("--out", default=None, metavar="DIR", help="default: the package's assets/agents/")
    h.add_argument("--replace", action="store_true",
                   help="ship even if the agent already there evaluated better (success, then completion)")
    h.add_argument("--json", action="store_true")
    h.set_defaults(func=cmd_ship)
    f = esub.add_parser("references", help="the experts and encoders driving alone on each scenario's evaluation "
                        "seeds (for the figure's table)")
    _common(f)
    f.add_argument("--scenario", default=None, help="one scenario (default: every scenario of the grid)")
    f.add_argument("--policies", nargs="+", default=None, metavar="POLICY",
                   help="drivers (default: the three demonstrators, follower, the encoders of the scenario's EMTS cells "
                        "and the protocol's shipped encoders)")
    f.add_argument("--no-finals", dest="no_finals", action="store_true",
                   help="only the cells' evaluation seeds, not the grid's final evaluations (held-out maps)")
    f.add_argument("--redo", action="store_true",
                   help="drive again the rows the file already holds (default: keep them and add the missing ones)")
    f.add_argument("--workers", type=int, default=2, help="parallel worker processes")
    f.set_defaults(func=cmd_references)
