"""``emts bench search``: root-simulations per second of the batched tree search.

The default stand-in recurrent function is cheap deterministic numpy (rewards, priors,
values and child actions hashed from the embedding and action), so the figure measures
the search machinery itself. ``bench_search`` takes any ``root`` + ``recurrent_fn``, so a
real network can be timed the same way.

Root-simulations per second = B * S / seconds per search, timed over ``repeats`` searches
after a first (warm-up) call, whose time -- numba compile or cache load -- is reported
separately. ``recurrent_seconds`` is the part spent inside ``recurrent_fn``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

import numpy as np

from emts.search.search import RecurrentFn, search
from emts.search.types import RecurrentOutput, RootOutput, SearchSettings


def stand_in_problem(batch: int, samples: int, action_dim: int, embedding_dim: int = 16, seed: int = 0
                     ) -> tuple[RootOutput, RecurrentFn]:
    """A root and a recurrent function of negligible cost (deterministic given the inputs)."""
    g = np.random.default_rng(seed)
    w_emb = g.normal(size=(embedding_dim, embedding_dim)).astype(np.float32) / np.sqrt(embedding_dim)
    w_act = g.normal(size=(action_dim, embedding_dim)).astype(np.float32)
    w_logit = g.normal(size=(embedding_dim, samples)).astype(np.float32)
    offsets = g.uniform(-1.0, 1.0, size=(samples, action_dim)).astype(np.float32)

    def heads(emb: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        logits = emb @ w_logit
        value = np.tanh(emb[:, 0])
        actions = np.tanh(emb[:, None, :action_dim] + offsets[None]) if embedding_dim >= action_dim else \
            np.broadcast_to(offsets, (emb.shape[0], samples, action_dim))
        return logits, value, np.ascontiguousarray(actions, dtype=np.float32)

    def recurrent_fn(params: Any, rng: np.random.Generator, action: np.ndarray, emb: np.ndarray):
        new_emb = np.tanh(emb @ w_emb + action @ w_act)
        logits, value, actions = heads(new_emb)
        reward = np.sin(3.0 * new_emb[:, 1])
        discount = np.ones(emb.shape[0])
        return RecurrentOutput(reward, discount, logits, value, actions), new_emb

    emb0 = g.normal(size=(batch, embedding_dim)).astype(np.float32)
    logits, value, actions = heads(emb0)
    return RootOutput(prior_logits=logits, value=value, embedding=emb0, actions=actions), recurrent_fn


def bench_search(root: RootOutput, recurrent_fn: RecurrentFn, settings: SearchSettings, *, params: Any = None,
                 repeats: int = 5, seed: int = 0) -> dict[str, Any]:
    """Time ``search(root, recurrent_fn, settings)``; returns a JSON-ready dict."""
    batch = int(np.asarray(root.value).reshape(-1).shape[0])
    rec_time = [0.0]

    def timed_fn(p, rng, action, emb):
        t = time.perf_counter()
        out = recurrent_fn(p, rng, action, emb)
        rec_time[0] += time.perf_counter() - t
        return out

    t0 = time.perf_counter()
    search(root, timed_fn, settings, np.random.default_rng(seed), params)
    first = time.perf_counter() - t0
    rec_time[0] = 0.0
    times = []
    for r in range(repeats):
        t = time.perf_counter()
        search(root, timed_fn, settings, np.random.default_rng(seed + 1 + r), params)
        times.append(time.perf_counter() - t)
    per_search = float(np.median(times))
    rec_per_search = rec_time[0] / max(repeats, 1)
    sims = batch * settings.num_simulations
    return {
        "bench": "search",
        "batch": batch,
        "simulations": settings.num_simulations,
        "samples": settings.num_samples,
        "action_dim": int(np.asarray(root.actions).shape[2]),
        "repeats": repeats,
        "seconds_per_search": per_search,
        "root_simulations_per_second": sims / per_search,
        "first_call_seconds": first,
        "recurrent_seconds_per_search": rec_per_search,
        "tree_root_simulations_per_second": sims / max(per_search - rec_per_search, 1e-12),
    }


def _run(args: argparse.Namespace) -> int:
    settings = SearchSettings(num_simulations=args.simulations, num_samples=args.samples,
                              root_exploration_fraction=0.25)
    root, fn = stand_in_problem(args.batch, args.samples, args.action_dim, args.embedding_dim, args.seed)
    res = bench_search(root, fn, settings, repeats=args.repeats, seed=args.seed)
    if args.json:
        print(json.dumps(res, sort_keys=True))
    else:
        print(f"search B={res['batch']} S={res['simulations']} K={res['samples']} A={res['action_dim']}: "
              f"{res['root_simulations_per_second']:,.0f} root-simulations/s "
              f"({res['seconds_per_search'] * 1e3:.2f} ms/search, {res['recurrent_seconds_per_search'] * 1e3:.2f} ms "
              f"in the recurrent fn; tree only {res['tree_root_simulations_per_second']:,.0f}/s); "
              f"first call {res['first_call_seconds']:.2f} s")
    return 0


def _positive(text: str) -> int:
    v = int(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {v}")
    return v


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--batch", type=_positive, default=8, help="roots searched together (B)")
    parser.add_argument("--simulations", type=_positive, default=100, help="simulations per search (S)")
    parser.add_argument("--samples", type=_positive, default=20, help="children per node (K)")
    parser.add_argument("--action-dim", type=_positive, default=3, help="action width (A)")
    parser.add_argument("--embedding-dim", type=_positive, default=16, help="stand-in embedding width")
    parser.add_argument("--repeats", type=_positive, default=5, help="timed searches after the warm-up")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.set_defaults(func=_run)


def register_bench(bench_subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``search`` sub-command to an argparse subparsers object; ``args.func(args)`` runs it."""
    parser = bench_subparsers.add_parser("search", help="time the batched tree search (stand-in recurrent fn)",
                                         description=__doc__.splitlines()[0])
    add_arguments(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m emts.search.bench", description=__doc__.splitlines()[0])
    add_arguments(parser)
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
