# "Close the left / middle / right drawer" with three drawers open, on the held-out layouts.
# MoFlo is trained on the two-drawer contrast only (paper, section 5.4): this is zero-shot.
name: disambig_three
tasks: [close_drawer_disambig_three]
layouts: [5, 6, 7, 8, 9]
styles: [0]
episodes: 9
seed: 1000
instruction_pool: train
start: {type: view_pose, jitter_m: 0.2, jitter_rad: 0.26}
navigator: {type: learned}  # pixels and text only (nav/learned.py); type semantic: the ground-truth upper bound
placer: {type: moflo}  # the shipped checkpoint for the task (MoFloSettings in moflo/settings.py)
planner: {type: ompl_rrtconnect}
follower: {type: pose_tracking}
policy: {type: bc_transformer}  # the shipped policy (artifacts/policy/)
record: {rerun: false}
output_dir: runs
