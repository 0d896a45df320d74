# The toy lane task (emts.training.toy): EMTS learns it in ~20 s on 2 CPU cores.
#   emts train --algo emts --scenario toy --out runs/toy
# The trainer applies these values itself for --scenario toy (emts.training.presets.TOY_PRESET);
# this file mirrors them as a starting point for experiments (--config configs/toy.yaml).
scenario: toy
env_steps: 20000
search:
  num_simulations: 16
  num_samples: 8
experts:
  alpha: {start: 0.5, end: 0.1, decay_steps: 20000}
  gamma: {start: 0.5, end: 0.0, decay_steps: 20000}
temperature: {kind: exponential, start: 1.0, end: 0.25, half_life_steps: 5000}
learner:
  lr: 0.001
  replay_ratio: 32
  min_replay_decisions: 64
replay:
  capacity_decisions: 20000
selfplay:
  workers: 16
  groups: 1
eval:
  every_env_steps: 2500
  episodes: 32
  workers: 32
checkpoint:
  every_env_steps: 2500
log:
  tensorboard: false
  every_decisions: 200
