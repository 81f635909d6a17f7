# The first shipped bc-transformer (v1, artifacts/policy/previous_v1/): manip.bc.config.CONFIGS["cpu_small"].
# Any BCConfig field set here overrides the base config's value.
base: cpu_small
