# EMTS on the highway in the default dense traffic at the 20 km/h passing limit, with the
# default recipe (its time-aware value: network.progress_input) except the braking primitives
# a stopped car still gets (docs/curves/emts_highway_clock).
#   emts train --config configs/emts_highway_clock.yaml --out runs/emts_highway_clock
algo: emts
scenario: highway
env_steps: 100000
env:
  min_mean_speed_kmh: 20.0
  reward: {crash: -5.0, out_of_road: -5.0, timeout: -5.0}
experts:
  primitive_stop_speed: 0.0   # keep the braking primitives when stopped
eval: {every_env_steps: 10000, episodes: 24}
checkpoint: {every_env_steps: 10000}
log: {export_curve: docs/curves/emts_highway_clock}
