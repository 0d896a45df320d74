"""The paper-highway EMTS curves of the gated-DART encoder set against the grid's set (docs/journal/2026-12-24-gated-dart-all-experts.md).

Run from the repository root: python docs/curves/paper/plot_gated_dart_set.py docs/curves/paper/emts_highway_gated_dart_set.png
"""
import csv, sys
import matplotlib; matplotlib.use("Agg")
import matplotlib.pyplot as plt
runs = [("grid cell, strict DAgger set (seed 0)", "results/paper/highway/emts/seed0/eval.csv", "k"),
        ("the same recipe and set, a second run (seed 0)", "docs/curves/paper/emts_highway_seed0_reanalyse.csv", "tab:gray"),
        ("gated DART set, seed 0", "results/experts/dart/emts_gated_set/seed0/eval.csv", "tab:red"),
        ("gated DART set, seed 1", "results/experts/dart/emts_gated_set/seed1/eval.csv", "tab:orange"),
        ("gated DART set, seed 2", "results/experts/dart/emts_gated_set/seed2/eval.csv", "tab:purple")]
import os
runs = [r for r in runs if os.path.exists(r[1])]
fig, axs = plt.subplots(1, 2, figsize=(10, 3.8))
for label, path, col in runs:
    rows = list(csv.DictReader(open(path)))
    if "seed 0" in label and "gated" in label:  # the untrained network's evaluation (a 40-step run, no update)
        rows = list(csv.DictReader(open("results/experts/dart/emts_gated_set/untrained/eval.csv"))) + rows
    x = [int(float(r["env_steps"])) / 1000 for r in rows]
    for ax, m in zip(axs, ("success_rate", "completion_rate")):
        ax.plot(x, [float(r[m]) for r in rows], "-o", ms=3, color=col, label=label)
for ax, t in zip(axs, ("success rate", "route completion")):
    ax.set_xlabel("env steps (k)"); ax.set_title(t + " (24 curve seeds, paper highway)", fontsize=9); ax.set_ylim(0, 1.02); ax.grid(alpha=0.3)
    ax.set_xlim(-2, 124)
axs[0].legend(fontsize=7)
fig.tight_layout(); fig.savefig(sys.argv[1], dpi=110)
