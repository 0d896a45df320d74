"""Latency of the MuZero network on one CPU thread: ``python -m emts.networks.bench``.

Prints the median latency (best of several rounds, to be robust to other processes on a
shared machine) of ``initial_inference``, ``recurrent_inference`` and ``sample_children``
for the continuous (EMTS) and discrete (49-action MuZero) configurations, and the network
share of one planning step (``initial + sims * (recurrent + sample_children)`` at B=1).
"""

from __future__ import annotations

import argparse
import time
from typing import Callable

import torch

from emts.networks.muzero import MuZeroNet, NetworkConfig, count_parameters


def median_seconds(fn: Callable[[], object], calls: int, rounds: int = 5, warmup: int = 20) -> float:
    for _ in range(warmup):
        fn()
    best = float("inf")
    for _ in range(rounds):
        ts = []
        for _ in range(calls):
            t0 = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t0)
        ts.sort()
        best = min(best, ts[len(ts) // 2])
    return best


def bench_config(cfg: NetworkConfig, *, k: int, sims: int, quick: bool) -> dict[str, float]:
    torch.manual_seed(0)
    net = MuZeroNet(cfg).eval()
    gen = torch.Generator().manual_seed(0)
    res: dict[str, float] = {}
    n_fast, n_slow = (200, 10) if quick else (2000, 50)
    with torch.inference_mode():
        for b in (1, 8):
            obs = torch.randint(0, 256, (b, cfg.in_channels, cfg.obs_height, cfg.obs_width), dtype=torch.uint8)
            res[f"initial_inference B={b} (ms)"] = 1e3 * median_seconds(lambda: net.initial_inference(obs), n_slow)
        for b in (1, 8, 20):
            state = torch.randn(b, cfg.state_dim)
            if cfg.action_kind == "discrete":
                action = torch.randint(0, cfg.num_actions, (b,))
            else:
                action = torch.rand(b, cfg.action_dim) * 2 - 1
            res[f"recurrent_inference B={b} (us)"] = 1e6 * median_seconds(lambda: net.recurrent_inference(state, action), n_fast)
        for b in (1, 8):
            policy = net.initial_inference(torch.zeros(b, cfg.in_channels, cfg.obs_height, cfg.obs_width, dtype=torch.uint8)).policy
            res[f"sample_children K={k} B={b} (us)"] = 1e6 * median_seconds(lambda: net.sample_children(policy, k, gen), n_fast)
    step = (res["initial_inference B=1 (ms)"] * 1e3
            + sims * (res["recurrent_inference B=1 (us)"] + res[f"sample_children K={k} B=1 (us)"]))
    res[f"network share of a {sims}-simulation step, B=1 (ms)"] = step / 1e3
    res["parameters"] = float(count_parameters(net))
    return res


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--k", type=int, default=20, help="children sampled per expansion")
    ap.add_argument("--sims", type=int, default=100, help="simulations per planning step")
    ap.add_argument("--frame-stack", type=int, default=1)
    ap.add_argument("--quick", action="store_true", help="fewer calls (for smoke tests)")
    args = ap.parse_args(argv)
    from emts.utils.torchsetup import setup_torch
    setup_torch(args.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), inference_mode")
    configs = {
        "continuous (EMTS: M=3 tanh mixture over z in (-1,1)^3)": NetworkConfig(frame_stack=args.frame_stack),
        "discrete (MuZero: 49 actions)": NetworkConfig(action_kind="discrete", frame_stack=args.frame_stack),
    }
    for name, cfg in configs.items():
        res = bench_config(cfg, k=args.k, sims=args.sims, quick=args.quick)
        print(f"\n{name}")
        for key, val in res.items():
            print(f"  {key:<52s} {val:10.0f}" if key == "parameters" else f"  {key:<52s} {val:10.3f}")


if __name__ == "__main__":
    main()
