"""Base placers: MoFlo and the baselines it is measured against.

* :mod:`moflo.config` - frozen model configs (``paper``, ``cpu_small``) and config diffs.
* :mod:`moflo.pointbert` - Point-BERT visual tokens, its checkpoints, masked-point pretraining.
* :mod:`moflo.text` - frozen per-token text encoders (offline MiniLM, CLIP from a weights file).
* :mod:`moflo.model` - the cross-attention pose model with its five heads, token caching and
  checkpoints.
* :mod:`moflo.pose` - the robot-centric pose encoding (every pose relative to the capture pose
  ``x0``, the frame of the ego cloud) and the flow-matching arithmetic; :mod:`moflo.gmm` - the
  N2M mixture density.
* :mod:`moflo.placer` - the ``place(observation, instruction, current_pose, context)``
  interface and the placer registry (``make_placer``). Candidate poses in front of fixtures
  and footprint tests are world geometry: :mod:`ovmm.world.sampler`.

``moflo.placer`` imports ``ovmm.world.camera`` (and so mujoco): import ``ovmm`` first.
"""
