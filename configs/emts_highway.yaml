# The longer highway run behind docs/curves/emts_highway.{csv,png}: configs/emts_highway_dagger.yaml
# with the first shipped expert encoders (behaviour cloning, not DAgger), no reserved prior for
# the primitives and Q = 0 for unvisited children (100 k env steps in about 35 min on 2 cores):
#   nice -n 10 emts train --config configs/emts_highway.yaml --out runs/emts_highway
# (resume an interrupted run with: emts train --resume runs/emts_highway)
base: emts_highway_dagger.yaml
experts:
  encoders: []               # the shipped encoders (src/emts/assets/experts/*.safetensors)
  primitive_prior_share: 0.0
search:
  unvisited_value: zero
log: {export_curve: docs/curves/emts_highway}
