# Three open drawers, the paper's protocol (appendix A): no retrieval, the robot starts in view of
# all three and the placer alone resolves "left / middle / right". MoFlo is trained on the
# two-drawer contrast only: zero-shot. disambig_three.yaml is the same episodes with the navigator.
name: disambig_three_from_start
tasks: [close_drawer_disambig_three]
layouts: [5, 6, 7, 8, 9]
styles: [0]
episodes: 9
seed: 1000
instruction_pool: train
start: {type: view_pose, jitter_m: 0.2, jitter_rad: 0.26}  # the drawers' midpoint view pose, jittered
navigator: {type: none}
placer: {type: moflo}
planner: {type: ompl_rrtconnect}
follower: {type: pose_tracking}
policy: {type: bc_transformer}
output_dir: runs
