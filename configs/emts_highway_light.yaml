# EMTS with its default recipe on the highway in light traffic (density 0.1 instead of 0.3) at
# the 20 km/h passing limit: in dense traffic the cars ahead move at 13-20 km/h, so a car that
# does not overtake times out; in light traffic the limit is met by driving well
# (docs/curves/emts_highway_light).
#   emts train --config configs/emts_highway_light.yaml --out runs/emts_highway_light
algo: emts
scenario: highway
env_steps: 60000
env:
  traffic_density: 0.1   # light traffic: the scenario default is 0.3
  min_mean_speed_kmh: 20.0
  reward:
    crash: -5.0          # x c4 = -50: a collision costs about five skills of progress, not one
    out_of_road: -5.0
    timeout: -5.0        # ... and so does running out of time: a stalled car must not look safer than a crash
eval: {every_env_steps: 10000, episodes: 24}
checkpoint: {every_env_steps: 10000}
log: {export_curve: docs/curves/emts_highway_light}
