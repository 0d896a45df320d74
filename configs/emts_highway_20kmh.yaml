# configs/emts_highway_clock.yaml without the time-aware value: the representation does not
# see the clock (docs/curves/emts_highway_20kmh). At 20 km/h the lane-keeping follower
# (expert-cruise) still times out in most routes it finishes, the overtaker succeeds in half.
#   emts train --config configs/emts_highway_20kmh.yaml --out runs/emts_highway_20kmh
base: emts_highway_clock.yaml
network:
  progress_input: false
log: {export_curve: docs/curves/emts_highway_20kmh}
