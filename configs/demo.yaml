# `make run` (emts.training.demo.run_demo): a short but real EMTS training on the MetaDrive
# highway with light traffic (density 0.1; the scenario default is 0.3) at a 20 km/h passing
# limit, about 7 minutes on a 2-core machine, then a greedy evaluation on held-out seeds.
# The settings are configs/emts_highway_light.yaml's, whose 60 k-step run took success from 0 to
# 0.96 (docs/training.md, "Session 7"); in the default dense traffic success stays 0 this early.
algo: emts
scenario: highway
env_steps: 24000
seed: 0
env:
  traffic_density: 0.1
  min_mean_speed_kmh: 20.0
  reward: {crash: -5.0, out_of_road: -5.0, timeout: -5.0}
network:
  action_embedding: 64
  speed_input: true
  progress_input: true
  log_std_min: -2.0
experts:
  encoders:
    - src/emts/assets/experts/dagger/expert-normal.safetensors
    - src/emts/assets/experts/dagger/expert-aggressive.safetensors
    - src/emts/assets/experts/dagger/expert-cruise.safetensors
  alpha: {start: 0.5, end: 0.1, decay_steps: 300000}
  gamma: {start: 0.5, end: 0.0, decay_steps: 300000}
  normalize_prior_terms: true
  primitive_children: 4
  primitive_stop_speed: 1.5
  primitive_prior_share: 0.2
search:
  num_simulations: 100   # paper: 100 simulations, K = 20 samples
  num_samples: 20
  unvisited_value: parent
targets: {discount: 0.97, td_steps: 5}
temperature: {kind: exponential, start: 1.0, end: 0.25, half_life_steps: 30000}
learner:
  replay_ratio: 64       # one 64-unroll update per decision
  min_replay_decisions: 256
selfplay:
  workers: 4             # 2 pipelined groups of 2 envs on 2 cores
  groups: 2
  random_child_fraction: 0.25
eval:
  every_env_steps: 8000
  episodes: 8
  workers: 2
checkpoint:
  every_env_steps: 8000
log:
  every_decisions: 100
