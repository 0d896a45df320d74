# `make run` (emts.training.demo.run_demo): a short but real EMTS training on the MetaDrive
# highway with light traffic (density 0.1; the scenario default is 0.3) at a 20 km/h passing
# limit, about 7 minutes on a 2-core machine, then a greedy evaluation on held-out seeds.
# Its settings are the base `demo` (emts.training.presets.DEMO_CONFIG) over EMTS's default
# recipe (emts.training.algorithms.EMTS_RECIPE); keys below override them.
#   emts train --config configs/demo.yaml --out runs/demo
base: demo
algo: emts
scenario: highway
