# Seen layouts in the two held-out styles (paper, 5.3: appearance robustness).
name: novel_style
tasks: [close_drawer, turn_on_microwave, turn_on_stove]
layouts: [0, 1, 2, 3, 4]
styles: [3, 4]
episodes: 2
seed: 5000
instruction_pool: train
start: {type: view_pose, jitter_m: 0.2, jitter_rad: 0.26}
navigator: {type: learned}  # pixels and text only (nav/learned.py); type semantic: the ground-truth upper bound
placer: {type: moflo}  # the shipped checkpoint for the task (MoFloSettings in moflo/settings.py)
planner: {type: ompl_rrtconnect}
follower: {type: pose_tracking}
policy: {type: bc_transformer}  # the shipped policy (artifacts/policy/)
output_dir: runs
