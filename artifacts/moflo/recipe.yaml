# The recipe of the shipped pose models: `ovmm train placer --recipe artifacts/moflo/recipe.yaml`
# trains every model in artifacts/moflo (Point-BERT's is moflo.pretrain's, see pointbert.json)
# from the corpora of `ovmm data placement` and the rollouts of `ovmm data rollouts`, and exports
# each with its card. Settings not given are moflo.train.TrainSettings' defaults; a run with
# `reflow` is followed by its reflow rounds (runs <name>_reflow, <name>_reflow2, ...), the last of
# which is exported. tests/moflo/test_recipe.py checks that each run's exported settings are the
# ones its card records. Schema: moflo/recipe.py.
config: cpu_small
pointbert: artifacts/moflo/pointbert.pt
data: runs/moflo_data  # the cards before session 27 call it runs/moflo_data_s3; their sha256 identify the corpora
runs_dir: runs/moflo_train
artifacts: artifacts/moflo
# Policy v4's rollouts (session 27: `ovmm data rollouts` with the shipped policy, split by task over
# two processes; the commands are in the cards and the README); MoFlo's first runs name policy v2's own
rollouts: [runs/rollouts/box_seed1_a.jsonl, runs/rollouts/box_seed1_b.jsonl, runs/rollouts/sampler_seed2_a.jsonl, runs/rollouts/sampler_seed2_b.jsonl]
runs:
  - name: moflo  # MoFlo on the five tasks
    train: main_train.npz
    val: main_val.npz
    settings: {epochs: 25, lr: 3.0e-4, rollouts: [runs/rollouts/box_seed0.jsonl, runs/rollouts/box_seed1.jsonl]}
    reflow:
      epochs: [30, 30, 60, 40]
      lr: [5.0e-5, 5.0e-5, 2.0e-4, 2.0e-4]
      ema: [0.0, 0.0, 0.999, 0.999]
      anchor_weight: [1.0, 1.0, 0.1, 0.1]
      batch: 64
      path_points: 16
  - name: moflo_handover  # session 28: moflo's last reflow round refined on the corpus with more navigator-handover views
    init_from: moflo_reflow4
    export_as: moflo
    train: main_nav_train.npz  # `ovmm data merge`: main_train + two renders with --main-nav-per-view 5 (README)
    val: main_val.npz
    settings: {epochs: 8, lr: 1.0e-4, lr_min: 1.0e-6, ema_decay: 0.999}
  - name: moflo_disambig  # MoFlo on the two-drawer task, from moflo's flow stage
    init_from: moflo
    train: disambig_train.npz
    val: disambig_val.npz
    settings: {epochs: 20, lr: 1.0e-4, lr_min: 1.0e-5,
               rollouts: [runs/rollouts/box_seed0.jsonl, runs/rollouts/box_seed1.jsonl]}
    reflow:
      epochs: [30, 30, 60, 40, 40]
      lr: [5.0e-5, 5.0e-5, 2.0e-4, 2.0e-4, 2.0e-4]
      ema: [0.0, 0.0, 0.999, 0.999, 0.999]
      anchor_weight: [1.0, 1.0, 0.1, 0.1, 0.1]
      batch: 64
      path_points: 16
  # The baselines train on MoFlo's corpus (main_nav_train.npz) since session 29, the paper's matched-corpus
  # protocol; session 27's fits read main_train.npz alone (their cards' `replaces`)
  - {name: regression, train: main_nav_train.npz, val: main_val.npz,
     settings: {head_kind: regression, epochs: 12, lr: 3.0e-4}}
  - {name: velocity_flow, train: main_nav_train.npz, val: main_val.npz,
     settings: {head_kind: velocity_flow, epochs: 12, lr: 3.0e-4}}
  - {name: score_only, train: main_nav_train.npz, val: main_val.npz,
     settings: {head_kind: score_only, epochs: 12, lr: 3.0e-4}}
  # N2M: one instruction-agnostic GMM per task, on the successful rollout poses
  - {name: n2m_turn_on_microwave, train: main_nav_train.npz, val: main_val.npz,
     settings: {head_kind: n2m, use_language: false, tasks: [turn_on_microwave], one_per_observation: true,
                epochs: 100, lr: 3.0e-4}}
  - {name: n2m_close_drawer, train: main_nav_train.npz, val: main_val.npz,
     settings: {head_kind: n2m, use_language: false, tasks: [close_drawer], one_per_observation: true,
                epochs: 100, lr: 3.0e-4}}
  - {name: n2m_close_single_door, train: main_nav_train.npz, val: main_val.npz,
     settings: {head_kind: n2m, use_language: false, tasks: [close_single_door], one_per_observation: true,
                epochs: 100, lr: 3.0e-4}}
  - {name: n2m_turn_on_sink_faucet, train: main_nav_train.npz, val: main_val.npz,
     settings: {head_kind: n2m, use_language: false, tasks: [turn_on_sink_faucet], one_per_observation: true,
                epochs: 100, lr: 3.0e-4}}
  - {name: n2m_turn_on_stove, train: main_nav_train.npz, val: main_val.npz,
     settings: {head_kind: n2m, use_language: false, tasks: [turn_on_stove], one_per_observation: true,
                epochs: 100, lr: 3.0e-4}}
  - {name: n2m_close_drawer_disambig, train: disambig_train.npz, val: disambig_val.npz,
     settings: {head_kind: n2m, use_language: false, tasks: [close_drawer_disambig], one_per_observation: true,
                epochs: 100, lr: 3.0e-4}}
