"""Manipulation: scripted experts, demonstrations and the fixed bc-transformer policy.

* :mod:`manip.experts`: one scripted (privileged, closed-loop) expert per task family, the
  ``EXPERTS`` registry and ``run_expert_episode``;
* :mod:`manip.obs`: the low-dimensional observation set shared by demos and the policy;
* :mod:`manip.demos`: MimicGen-style spread demonstrations in robomimic's HDF5 layout.
"""
