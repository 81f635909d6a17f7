# The paper's disambiguation protocol (appendix A): no retrieval. The robot starts between the two
# open drawers, both in view, and the placer alone decides from that view which drawer the
# instruction names. An instruction-agnostic placer (n2m) commits to one pose whatever the prompt.
# disambig.yaml is the same episodes with the navigator, which picks the named drawer's view first.
name: disambig_from_start
tasks: [close_drawer_disambig]
layouts: [5, 6, 7, 8, 9]
styles: [0]
episodes: 10
seed: 2000
instruction_pool: train
start: {type: view_pose, jitter_m: 0.2, jitter_rad: 0.26}  # the midpoint view pose, jittered
navigator: {type: none}
placer: {type: moflo}
planner: {type: ompl_rrtconnect}
follower: {type: pose_tracking}
policy: {type: bc_transformer}
output_dir: runs
