# The paper's Table 1 protocol: five tasks, the five training layouts, 20 episodes per task.
# Compare placers with --set placer.type=n2m (or reachability, random, oracle, ...).
name: five_tasks
tasks: [turn_on_microwave, close_drawer, close_single_door, turn_on_sink_faucet, turn_on_stove]
layouts: [0, 1, 2, 3, 4]
styles: [0]
episodes: 4
seed: 3000
instruction_pool: train
start: {type: view_pose, jitter_m: 0.2, jitter_rad: 0.26}
navigator: {type: learned}  # pixels and text only (nav/learned.py); type semantic: the ground-truth upper bound
placer: {type: moflo}  # the shipped checkpoint for the task (MoFloSettings in moflo/settings.py)
planner: {type: ompl_rrtconnect}
follower: {type: pose_tracking}
policy: {type: bc_transformer}  # the shipped policy (artifacts/policy/)
output_dir: runs
