# `make run` (emts.training.demo.run_demo): a short but real EMTS training on the highway,
# about 12 minutes on a 2-core machine, then a greedy evaluation on held-out seeds.
algo: emts
scenario: highway
env_steps: 24000
seed: 0
search:
  num_simulations: 100   # paper: 100 simulations, K = 20 samples
  num_samples: 20
learner:
  replay_ratio: 16       # each collected decision is trained on ~16 times
  min_replay_decisions: 256
selfplay:
  workers: 4             # 2 pipelined groups of 2 envs on 2 cores
  groups: 2
eval:
  every_env_steps: 8000
  episodes: 6
  workers: 2
checkpoint:
  every_env_steps: 8000
log:
  every_decisions: 100
