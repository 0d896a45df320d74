# The longer highway run behind docs/curves/emts_highway.{csv,png} (session 3 ran it to 106 k steps
# at about 70 env steps/s; the full 150 k take about 40 min on the quiet 2-core machine):
#   nice -n 10 emts train --config configs/emts_highway.yaml --out runs/emts_highway
# (resume an interrupted run with: emts train --resume runs/emts_highway)
algo: emts
scenario: highway
env_steps: 150000
seed: 0
experts:
  alpha: {start: 0.5, end: 0.1, decay_steps: 100000}
  gamma: {start: 0.5, end: 0.0, decay_steps: 100000}
temperature: {kind: exponential, start: 1.0, end: 0.25, half_life_steps: 30000}
learner:
  replay_ratio: 64       # one 64-unroll update per 1 s decision (an update costs ~0.09 s on one core)
  min_replay_decisions: 256
network:
  action_embedding: 64   # the skill enters the dynamics as 64 features, not 3 raw inputs (docs/training.md)
selfplay:
  workers: 4
  groups: 2
  random_child_fraction: 0.15   # execute a uniformly drawn root child in 15 % of self-play decisions
eval:
  every_env_steps: 10000
  episodes: 24
  workers: 2
checkpoint:
  every_env_steps: 10000
log:
  every_decisions: 200
  export_curve: docs/curves/emts_highway
