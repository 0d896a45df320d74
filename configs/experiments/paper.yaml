# The paper's experiment (Fig. 4): EMTS and the four baselines on the three scenarios of the
# paper protocol, seed 0 for every algorithm and seeds 0-2 for EMTS, 150 k env steps per cell.
#   nice -n 10 emts experiment run configs/experiments/paper.yaml --max-hours 6   # again until done
#   emts experiment status configs/experiments/paper.yaml
#   emts figures results/paper --out docs/figures/paper
# Guide, schema and cell sizing: docs/experiments.md. Cells train one at a time, each in its own
# `emts train` process; results/paper/ (curves, configs, run info) is committed, runs/paper/ is not.
name: paper
env_steps: 150000
scenarios: [intersection, highway, roundabout]
seeds: [0]

# Learner compute per env step, the same for all (per decision it differs: EMTS decides once per
# 10-step skill, the baselines every step): 0.025 updates of 64 unrolls per env step, i.e. replay
# ratio 16 for EMTS and 1.6 for the baselines; learning starts after 2,560 env steps.
updates_per_env_step: 0.025
learning_starts_env_steps: 2560

held_equal:
  env:
    protocol: paper          # the authors' scenarios (docs/scenarios.md); evaluation on the paper maps
  search:
    num_samples: 20          # K (paper)
    num_simulations: 100     # (paper)
  network:                   # the same representation, dynamics and prediction sizes for all
    hidden_channels: 64
    downsample_steps: 4
    num_res_blocks: 1
    state_dim: 256
    hidden_dim: 256
    num_dynamics_blocks: 1
  learner:
    batch_size: 64
    lr: 0.0003
  replay:
    capacity_decisions: 100000
  temperature: {kind: exponential, start: 1.0, end: 0.25, half_life_steps: 50000}
  eval:
    every_env_steps: 10000
    episodes: 24             # greedy, no root noise, the same seeds at every evaluation
    workers: 4               # 1.2-1.45x the evaluation rate of 2 on 2 cores (docs/benchmarks.md, bench eval)
  selfplay: {workers: 4, groups: 2}
  checkpoint: {every_env_steps: 10000, every_minutes: 10.0, keep: 3}
  log: {tensorboard: false, every_decisions: 500}

# The curves are on the paper's maps (training and evaluation share them, as in the paper); each
# finished cell's last network is also evaluated once on maps it never trained on.
final_evaluations:
  heldout_maps: {maps: heldout}

algorithms:
  # hours_per_cell: one cell's wall time on a quiet 2-core machine (docs/experiments.md, Sizing);
  # `--max-hours` does not start a cell from 0 with less time left (runs/ may not outlive the period)
  emts:
    env_steps_per_decision: 10   # one 1 s skill of 10 env steps per decision
    hours_per_cell: 3.5
    seeds: [0, 1, 2]
    settings:
      experts:                   # the expert schedules decay over the cell's budget
        alpha: {start: 0.5, end: 0.1, decay_steps: 150000}
        gamma: {start: 0.5, end: 0.0, decay_steps: 150000}
        expert_children: true    # the first 3 of the K root children are the experts' latents
        equal_peaks: true        # each encoder's density over its own peak in the prior's max
        # the authors' expert loss, 5 * MSE(mixture means, expert latents): removes the 10 k dip
        # of the paper highway, level with the old recipe at 30 k
        # (docs/journal/2026-12-17-experts-aux-loss.md)
        aux_loss_weight: 5.0
      # f's spread floor: without it f collapses onto the expert latents it is trained towards
      # (docs/journal/2026-12-17-expert-children.md)
      network: {log_std_min: -1.5}
      # MuZero Reanalyse of half of each batch with the current network: completion 0.90-0.93 at
      # 20-30 k on the paper highway against 0.76-0.77 without (one seed; EMTS only, the
      # baselines train without it; docs/journal/2026-12-18-consistency-and-reanalyse.md)
      targets: {reanalyse_fraction: 0.5}
      # Gumbel MuZero's root over 8 of the K children, the same 100 simulations (ahead of pUCT on
      # the paper highway and roundabout: docs/journal/2026-12-17-gumbel-root-100-simulations.md);
      # sigma(q)'s scale ramps 0.01 -> 0.1 over the budget so the young model's Q does not pull f
      # to its fast skills (docs/journal/2026-12-17-expert-children.md)
      search:
        root_selection: gumbel
        max_considered: 8
        value_scale: 0.1
        value_scale_start: 0.01
        value_scale_ramp_steps: 150000
    scenario_settings:           # experts.weights: each encoder's completion driving alone there
      # the highway's own encoders, from noise-injected demonstrations and a gated expert round
      # (docs/journal/2026-12-24-gated-set-joins-the-grid.md)
      highway:
        experts:
          encoders: [src/emts/assets/experts/dart-highway/expert-normal.safetensors,
                     src/emts/assets/experts/dart-highway/expert-aggressive.safetensors,
                     src/emts/assets/experts/dart-highway/expert-cruise.safetensors]
          weights: [0.57, 0.03, 0.41]                            # normal, aggressive, cruise
      # the roundabout's aggressive and cruise encoders from the same recipe, beside the DAgger normal one
      # (docs/journal/2026-12-24-gated-set-on-the-roundabout.md)
      # the authors' roundabout discount of 0.9 per decision (ten 1 s skills of horizon): success
      # 0.10 / 0.05 / 0.10 over 60-150 k against 0.05 / 0.00 / 0.03 at 0.97, seeds 0-2
      # (docs/journal/2026-12-25-roundabout-discount-joins-the-grid.md)
      roundabout:
        targets: {discount: 0.9}
        experts:
          encoders: [src/emts/assets/experts/dagger/expert-normal.safetensors,
                     src/emts/assets/experts/dart-roundabout/expert-aggressive.safetensors,
                     src/emts/assets/experts/dart-roundabout/expert-cruise.safetensors]
          weights: [0.17, 0.28, 0.35]                            # normal, aggressive, cruise
      intersection: {experts: {weights: [0.41, 0.22, 0.24]}}
  muzero: {hours_per_cell: 4.5}              # 49 discrete actions, full expansion
  smz-discrete: {hours_per_cell: 5.0}        # K of the 49 actions sampled
  smz-continuous: {hours_per_cell: 5.0}      # K continuous actions sampled
  efficient-imitate:                         # recorded by the runner before its first cell if none exist
    hours_per_cell: 5.0
    demonstrations: {expert: expert-normal, episodes: 24}
