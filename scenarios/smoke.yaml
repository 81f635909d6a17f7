# About a minute end to end: two three-drawer episodes on a held-out layout, with stages that need
# no training (ground-truth semantic retrieval, the reachability placer, the scripted expert).
name: smoke
tasks: [close_drawer_disambig_three]
layouts: [5]
styles: [0]
episodes: 2
seed: 0
instruction_pool: train
start: {type: view_pose, jitter_m: 0.2, jitter_rad: 0.26}
navigator: {type: semantic, memory_spacing_m: 0.75, memory_headings: 4}
placer: {type: reachability}
planner: {type: ompl_rrtconnect, clearance_m: 0.05, time_budget_s: 1.0}
follower: {type: pose_tracking, tolerance_m: 0.02, tolerance_rad: 0.035, timeout_s: 30.0}
policy: {type: scripted_expert}
record: {rerun: true, actions: true}
output_dir: runs
