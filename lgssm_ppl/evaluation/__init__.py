"""Section IV's evaluation of a trained model, one module per experiment, each with its ``record_*``.

- :mod:`~lgssm_ppl.evaluation.episodes`: logged episodes as the experiments read them.
- :mod:`~lgssm_ppl.evaluation.prediction`: prediction from corrupted initial frames (IV-A1).
- :mod:`~lgssm_ppl.evaluation.latent`: latent structure (IV-A).
- :mod:`~lgssm_ppl.evaluation.ood`: α as an out-of-distribution detector.
- :mod:`~lgssm_ppl.evaluation.control`: scoring closed-loop control logs (IV-B).
- :mod:`~lgssm_ppl.evaluation.evaluate`: ``lgssm evaluate``, the command that drives them.
- :mod:`~lgssm_ppl.evaluation.replay`: ``lgssm replay``, its offline reader of logs.

The scores themselves (tracking cost, ROC AUC, intervals) are :mod:`lgssm_ppl.metrics`.
Submodules load on use: importing the package imports nothing.
"""
