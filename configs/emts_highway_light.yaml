# Session 7: the highway with light traffic (density 0.1 instead of 0.3) at the 20 km/h passing
# limit, with the time-aware value of configs/emts_highway_clock.yaml and no braking primitives
# for a stopped car. Why: at density 0.3 the cars ahead move at 13-20 km/h, so a car that does
# not overtake times out, and none of the runs learned to overtake within 100 k steps; with
# light traffic the limit is met by driving well, and success does rise (docs/training.md,
# "Session 7").
#   emts train --config configs/emts_highway_light.yaml --out runs/emts_highway_light
#
algo: emts
scenario: highway
env_steps: 60000
seed: 0
env:
  traffic_density: 0.1   # light traffic: the scenario default is 0.3
  min_mean_speed_kmh: 20.0
  reward:
    crash: -5.0          # x c4 = -50: a collision costs about five skills of progress, not one
    out_of_road: -5.0
    timeout: -5.0        # ... and so does running out of time: a stalled car must not look safer than a crash
network:
  action_embedding: 64   # the skill enters the dynamics as 64 features, not 3 raw inputs
  speed_input: true      # the representation gets the ego speed, as the decoder and the encoders do
  progress_input: true   # ... and the clock: [time left fraction, route left fraction]
  log_std_min: -2.0      # keeps f's components from collapsing to the std floor
experts:
  encoders:               # the DAgger-trained encoders (docs/experts.md, "Mixed control")
    - src/emts/assets/experts/dagger/expert-normal.safetensors
    - src/emts/assets/experts/dagger/expert-aggressive.safetensors
    - src/emts/assets/experts/dagger/expert-cruise.safetensors
  alpha: {start: 0.5, end: 0.1, decay_steps: 300000}
  gamma: {start: 0.5, end: 0.0, decay_steps: 300000}
  normalize_prior_terms: true   # raw densities let a sharp f take all the prior mass
  primitive_children: 4         # straight brake / hold / brake / accelerate children
  primitive_stop_speed: 1.5     # m/s: below it hard brake and brake are copies of hold; leave them out
  primitive_prior_share: 0.2    # ... with a fifth of the root prior: under P_adj they get ~0 and are never visited
search:
  unvisited_value: parent       # an unvisited child scores its parent's value, not the tree's minimum (Q = 0)
targets:
  discount: 0.97         # per 1 s skill: MuZero's 0.997 per 0.1 s step; 0.9 (authors) sees only ~10 s ahead
  td_steps: 5
temperature: {kind: exponential, start: 1.0, end: 0.25, half_life_steps: 30000}
learner:
  replay_ratio: 64       # one 64-unroll update per 1 s decision (an update costs ~0.09 s on one core)
  min_replay_decisions: 256
selfplay:
  workers: 4
  groups: 2
  random_child_fraction: 0.25   # execute a uniformly drawn root child in a quarter of self-play decisions
eval:
  every_env_steps: 10000
  episodes: 24
  workers: 2
checkpoint:
  every_env_steps: 10000
log:
  every_decisions: 200
  export_curve: docs/curves/emts_highway_light
