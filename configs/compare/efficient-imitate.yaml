# Side-by-side comparison on the highway at one budget (10 k env steps: about 17 min of driving):
#   emts train --config configs/compare/efficient-imitate.yaml --out runs/compare/efficient-imitate
# then: emts figures runs/compare/* --out docs/figures
# Equal learning compute per environment step: EMTS trains 16 unroll samples per 1 s decision,
# the per-step baselines 1.6 per 0.1 s decision (the same learner updates per env step), and
# learning starts after the same 2,560 env steps. The algorithm presets (emts.training.algorithms)
# set discount / td / unroll per decision; K = 20 samples, 100 simulations for all.
algo: efficient-imitate
scenario: highway
env_steps: 10000
seed: 0
temperature: {half_life_steps: 5000}
learner: {replay_ratio: 1.6, min_replay_decisions: 2560}
eval: {every_env_steps: 5000, episodes: 6}
checkpoint: {every_env_steps: 5000}
log: {every_decisions: 1000}
