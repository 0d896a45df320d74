# Baseline muzero on the highway (the trainer applies the same preset: emts.training.presets).
#   emts train --config configs/muzero.yaml --out runs/muzero_highway
# Per-step decisions: discount 0.99 per 0.1 s step (0.9 per second, as EMTS's 0.9 per 1 s skill),
# MuZero's td_steps 5 and unroll 5; paper search settings (K = 20 samples, 100 simulations).
algo: muzero
scenario: highway
env_steps: 1000000
targets:
  discount: 0.99
  td_steps: 5
  unroll_steps: 5
  policy_target: visits
