# "Close the left / right drawer" with two drawers open, on the held-out layouts (paper, 5.4).
name: disambig
tasks: [close_drawer_disambig]
layouts: [5, 6, 7, 8, 9]
styles: [0]
episodes: 10
seed: 2000
instruction_pool: train
start: {type: view_pose, jitter_m: 0.2, jitter_rad: 0.26}
navigator: {type: learned}  # pixels and text only (nav/learned.py); type semantic: the ground-truth upper bound
placer: {type: moflo}  # the shipped checkpoint for the task (MoFloSettings in moflo/settings.py)
planner: {type: ompl_rrtconnect}
follower: {type: pose_tracking}
policy: {type: bc_transformer}  # the shipped policy (artifacts/policy/)
output_dir: runs
