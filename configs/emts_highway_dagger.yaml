# EMTS on the highway with the DAgger-trained expert encoders at the scenario's default time
# limit and reward, without the time-aware value and with the authors' horizon (discount 0.9,
# td_steps 2) (docs/curves/emts_highway_dagger).
#   emts train --config configs/emts_highway_dagger.yaml --out runs/emts_highway_dagger
algo: emts
scenario: highway
env_steps: 100000
network:
  progress_input: false
experts:
  primitive_stop_speed: 0.0
targets: {discount: 0.9, td_steps: 2}
eval: {every_env_steps: 10000, episodes: 24}
checkpoint: {every_env_steps: 10000}
log: {export_curve: docs/curves/emts_highway_dagger}
