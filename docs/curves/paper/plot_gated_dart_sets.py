"""The paper grid's EMTS cells guided by the gated-DART encoders (seeds 0-2, as many as have run)
against the cell the DAgger set guided (docs/journal/2026-12-24-gated-set-joins-the-grid.md,
docs/journal/2026-12-24-gated-set-on-the-roundabout.md), and the cells continued past the grid's
150 k where they were (docs/journal/2026-12-24-roundabout-seed2-highway-300k-intersection-time.md).

Run from the repository root:
  python docs/curves/paper/plot_gated_dart_sets.py highway docs/curves/paper/emts_highway_gated_dart_set.png
  python docs/curves/paper/plot_gated_dart_sets.py roundabout docs/curves/paper/emts_roundabout_gated_dart_set.png
"""
import csv
import os
import sys

import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt

# per scenario: the untrained network's evaluation of runs whose curve starts at 10 k (4 decisions,
# no learner update), and the DAgger-set curves to compare with
SETTINGS = {
    "highway": dict(
        untrained={0: "results/experts/dart/emts_gated_set/untrained/eval.csv",
                   1: "results/experts/dart/emts_gated_set/untrained_seed1/eval.csv",
                   2: "results/experts/dart/emts_gated_set/untrained_seed2/eval.csv"},
        # the cells the paper-300k grid continues from 150 k to 300 k (their rows past 150 k)
        continued={k: f"results/paper-300k/highway/emts/seed{k}/eval.csv" for k in (0, 1, 2)},
        others=[("DAgger set, grid cell (seed 0)", "results/paper/highway/emts/seed0/superseded/4/eval.csv", "k"),
                ("DAgger set, a second run (seed 0)", "docs/curves/paper/emts_highway_seed0_reanalyse.csv", "tab:gray")]),
    "roundabout": dict(
        untrained={0: "results/experts/dart/roundabout_untrained_emts/eval.csv"},
        others=[("DAgger set, grid cell (seed 0)", "results/paper/roundabout/emts/seed0/superseded/3/eval.csv", "k")]),
}
COLORS = ("tab:red", "tab:orange", "tab:purple")


def rows(path):
    return list(csv.DictReader(open(path))) if path and os.path.exists(path) else []


scenario, out = sys.argv[1], sys.argv[2]
cfg, cells = SETTINGS[scenario], f"results/paper/{scenario}/emts"
fig, axs = plt.subplots(1, 2, figsize=(10, 3.8))
metrics = ("success_rate", "completion_rate")
for label, path, col in cfg["others"]:
    r = rows(path)
    for ax, m in zip(axs, metrics):
        ax.plot([int(float(x["env_steps"])) / 1000 for x in r], [float(x[m]) for x in r], "-o", ms=3, color=col, lw=1, label=label)
per_seed = []
for seed, col in enumerate(COLORS):
    trained = rows(f"{cells}/seed{seed}/eval.csv")
    if not trained:
        continue
    r = (rows(cfg["untrained"].get(seed)) if float(trained[0]["env_steps"]) > 0 else []) + trained
    last = float(trained[-1]["env_steps"])
    r += [x for x in rows(cfg.get("continued", {}).get(seed)) if float(x["env_steps"]) > last]
    per_seed.append({round(int(float(x["env_steps"])) / 10000): x for x in r})
    for ax, m in zip(axs, metrics):
        ax.plot([int(float(x["env_steps"])) / 1000 for x in r], [float(x[m]) for x in r], "-o", ms=3, color=col, lw=1,
                alpha=0.6, label=f"gated DART set, seed {seed}")
if len(per_seed) > 1:
    common = sorted(set.intersection(*(set(s) for s in per_seed)))
    for ax, m in zip(axs, metrics):
        ax.plot([10 * k for k in common], [sum(float(s[k][m]) for s in per_seed) / len(per_seed) for k in common], "-",
                color="tab:blue", lw=2.5, label=f"gated DART set, mean of {len(per_seed)} seeds")
for ax, t in zip(axs, ("success rate", "route completion")):
    ax.set_xlabel("env steps (k)"); ax.set_title(f"{t} (24 curve seeds, paper {scenario})", fontsize=9)
    ax.set_ylim(0, 1.02); ax.grid(alpha=0.3); ax.set_xlim(-2, ax.get_xlim()[1])
    if cfg.get("continued"):
        ax.axvline(150, color="k", ls=":", lw=1)  # the grid's budget; beyond it, the continued cell
axs[0].legend(fontsize=6.5)
fig.tight_layout(); fig.savefig(out, dpi=110)
