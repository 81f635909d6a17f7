# The shipped bc-transformer (artifacts/policy/bc_transformer.pt): manip.bc.config.CONFIGS["cpu_small"].
# Any BCConfig field set here overrides the base config's value.
base: cpu_small
