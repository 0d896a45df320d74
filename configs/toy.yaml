# The toy lane task (emts.training.toy): EMTS learns it in ~20 s on 2 CPU cores.
#   emts train --algo emts --scenario toy --out runs/toy
# Its settings are the toy scenario's preset (emts.training.scenarios.ToyScenario.preset); this
# file is a starting point for experiments (--config configs/toy.yaml): add the keys to change.
algo: emts
scenario: toy
