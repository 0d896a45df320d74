"""The paper-highway EMTS cells guided by the gated-DART encoder set (seeds 0-2) against the cell the
DAgger set guided (docs/journal/2026-12-24-gated-set-joins-the-grid.md).

Run from the repository root: python docs/curves/paper/plot_gated_dart_set.py docs/curves/paper/emts_highway_gated_dart_set.png
"""
import csv
import os
import sys

import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt

CELLS = "results/paper/highway/emts"
UNTRAINED = {0: "results/experts/dart/emts_gated_set/untrained/eval.csv",  # 4 decisions, no learner update
             1: "results/experts/dart/emts_gated_set/untrained_seed1/eval.csv",
             2: "results/experts/dart/emts_gated_set/untrained_seed2/eval.csv"}
OTHERS = [("DAgger set, grid cell (seed 0)", f"{CELLS}/seed0/superseded/4/eval.csv", "k"),
          ("DAgger set, a second run (seed 0)", "docs/curves/paper/emts_highway_seed0_reanalyse.csv", "tab:gray")]
COLORS = ("tab:red", "tab:orange", "tab:purple")


def rows(path):
    return list(csv.DictReader(open(path))) if os.path.exists(path) else []


fig, axs = plt.subplots(1, 2, figsize=(10, 3.8))
metrics = ("success_rate", "completion_rate")
for label, path, col in OTHERS:
    r = rows(path)
    for ax, m in zip(axs, metrics):
        ax.plot([int(float(x["env_steps"])) / 1000 for x in r], [float(x[m]) for x in r], "-o", ms=3, color=col, lw=1, label=label)
per_seed = []
for seed, col in enumerate(COLORS):
    r = rows(UNTRAINED[seed]) + rows(f"{CELLS}/seed{seed}/eval.csv")
    per_seed.append({round(int(float(x["env_steps"])) / 10000): x for x in r})
    for ax, m in zip(axs, metrics):
        ax.plot([int(float(x["env_steps"])) / 1000 for x in r], [float(x[m]) for x in r], "-o", ms=3, color=col, lw=1,
                alpha=0.6, label=f"gated DART set, seed {seed}")
common = sorted(set.intersection(*(set(s) for s in per_seed)))
for ax, m in zip(axs, metrics):
    ax.plot([10 * k for k in common], [sum(float(s[k][m]) for s in per_seed) / 3 for k in common], "-", color="tab:blue",
            lw=2.5, label="gated DART set, mean of seeds 0-2")
for ax, t in zip(axs, ("success rate", "route completion")):
    ax.set_xlabel("env steps (k)"); ax.set_title(t + " (24 curve seeds, paper highway)", fontsize=9)
    ax.set_ylim(0, 1.02); ax.grid(alpha=0.3); ax.set_xlim(-2, 154)
axs[0].legend(fontsize=6.5)
fig.tight_layout(); fig.savefig(sys.argv[1], dpi=110)
