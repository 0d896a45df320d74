# The paper's roundabout scenario as the authors' public configuration builds it (docs/scenarios.md).
# Every fact (map, lanes, traffic, time limit, reward, map sets) is the record in
# src/emts/envs/protocols.py; env.maps picks the evaluation maps: paper (the ten training maps,
# the paper's number) or heldout (maps never trained on). Use with:
#   emts evaluate --config configs/scenarios/paper/roundabout.yaml --env.maps heldout ...
env:
  scenario: roundabout
  protocol: paper
