# The paper grid's EMTS cells trained on from 150 k to 300 k env steps (issue 20 allows EMTS
# 300 k to reach the paper's peaks; the equal-budget comparison stays paper.yaml's 150 k). Every
# setting is paper.yaml's: a cell here starts as a copy of that grid's finished run and resumes it.
#   nice -n 5 emts experiment run configs/experiments/paper-300k.yaml --cells 'highway/*' --max-hours 3
#   emts experiment status configs/experiments/paper-300k.yaml
# results/paper-300k/ (curves from 0 to 300 k, configs, run info, held-out maps) is committed.
name: paper-300k
continues: paper.yaml
env_steps: 300000
algorithms: [emts]
