# The paper's highway scenario (section IV-A.1). Use with: emts evaluate --config configs/scenarios/highway.yaml ...
env:
  scenario: highway
  traffic_density: 0.3
  min_mean_speed_kmh: 25.0   # strict time limit: route length / this speed
  lanes: 3
  reward:
    c1: 1.0     # R_driving: metres of route progress
    c2: 0.1     # R_speed: speed / max_speed_kmh
    c3: 0.2     # R_jerk: -|a_t - a_{t-1}|^2 / 8
    c4: 10.0    # R_termination: success / crash / out of road / timeout
