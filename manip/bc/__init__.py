"""The multi-task bc-transformer manipulation policy: config, network, data, training, evaluation.

* :mod:`manip.bc.config`: named configs (``robomimic_default``, the shipped ``cpu_small``, ``tiny``).
* :mod:`manip.bc.model`: causal transformer over observation frames with a GMM action head.
* :mod:`manip.bc.data`: demo windows, normalisation statistics, training paraphrases.
* :mod:`manip.bc.train`: :func:`train_policy` (logged, checkpointed every epoch, resumable).
* :mod:`manip.bc.evaluate`: :func:`evaluate_policy` from the oracle pose.

The policy itself is ``bc_transformer`` in :mod:`manip.policies`. Submodules are imported on use
(torch and the simulator are heavy).
"""
