# Baseline muzero on the highway; its algorithm preset (emts.training.algorithms) sets the
# per-step horizon: discount 0.99 per 0.1 s step (0.9 per second, as EMTS's 0.9 per 1 s skill),
# MuZero's td_steps 5 and unroll 5; paper search settings (K = 20 samples, 100 simulations).
#   emts train --config configs/muzero.yaml --out runs/muzero_highway
algo: muzero
scenario: highway
env_steps: 1000000
