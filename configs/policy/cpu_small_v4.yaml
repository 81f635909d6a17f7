# The shipped bc-transformer (v4, artifacts/policy/bc_transformer.pt): v2's network, 30 epochs.
# python -m manip.retrain --out DIR --config configs/policy/cpu_small_v4.yaml
base: cpu_small_v2
name: cpu_small_v4
epochs: 30
