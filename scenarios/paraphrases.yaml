# Table 1 protocol with every instruction drawn from the held-out paraphrase pool (paper, 5.3).
name: paraphrases
tasks: [turn_on_microwave, close_drawer, close_single_door, turn_on_sink_faucet, turn_on_stove]
layouts: [0, 1, 2, 3, 4]
styles: [0]
episodes: 4
seed: 4000
instruction_pool: heldout
start: {type: view_pose, jitter_m: 0.2, jitter_rad: 0.26}
navigator: {type: learned}  # pixels and text only (nav/learned.py); type semantic: the ground-truth upper bound
placer: {type: moflo}  # the shipped checkpoint for the task (MoFloSettings in moflo/settings.py)
planner: {type: ompl_rrtconnect}
follower: {type: pose_tracking}
policy: {type: bc_transformer}  # the shipped policy (artifacts/policy/)
output_dir: runs
