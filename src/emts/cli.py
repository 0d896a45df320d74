"""The ``emts`` command line.

Each area registers its own sub-commands (``register(subparsers)``) and benchmarks
(``register_bench(bench_subparsers)``); heavy imports (torch, MetaDrive) happen inside the
handlers so ``emts --help`` is instant. User errors print one line and exit non-zero.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys

from emts.errors import UserError

# (module, has register, has register_bench); modules not present in this build are skipped.
_AREAS = [
    ("emts.evaluation.cli", True, True),
    ("emts.skills.cli", True, True),
    ("emts.experts.cli", True, False),
    ("emts.search.bench", False, True),
    ("emts.training.cli", True, True),
    ("emts.evaluation.figures", True, False),
    ("emts.evaluation.render", True, False),
    ("emts.experiments.cli", True, False),
    ("emts.pipeline", True, False),
]


def _load_area(name: str):
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError as exc:
        if exc.name and (name == exc.name or name.startswith(exc.name + ".")):
            return None
        raise


def build_parser() -> argparse.ArgumentParser:
    from emts import __version__

    parser = argparse.ArgumentParser(prog="emts", description="Expert-guided Motion-encoding Tree Search for driving (MetaDrive).")
    parser.add_argument("--version", action="version", version=f"emts {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    bench = sub.add_parser("bench", help="measure speed; prints JSON").add_subparsers(dest="bench_target", metavar="TARGET")
    bench.required = True
    for name, has_cmd, has_bench in _AREAS:
        mod = _load_area(name)
        if mod is None:
            continue
        if has_cmd:
            mod.register(sub)
        if has_bench:
            mod.register_bench(bench)
    return parser


def print_result(obj, as_json: bool, table_keys: list[str] | None = None) -> None:
    """One JSON object on stdout (``--json``) or an aligned key/value table."""
    if as_json:
        sys.stdout.write(json.dumps(obj, sort_keys=True, default=str) + "\n")
        return
    keys = table_keys or [k for k, v in obj.items() if not isinstance(v, (dict, list))]
    width = max(len(k) for k in keys)
    for k in keys:
        v = obj.get(k)
        sys.stdout.write(f"{k:<{width}}  {v:.3f}\n" if isinstance(v, float) else f"{k:<{width}}  {v}\n")


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        rc = args.func(args)
        return int(rc or 0)
    except UserError as exc:
        sys.stderr.write(f"emts: error: {exc}\n")
        return exc.exit_code
    except KeyboardInterrupt:
        sys.stderr.write("emts: interrupted\n")
        return 130


if __name__ == "__main__":
    sys.exit(main())
