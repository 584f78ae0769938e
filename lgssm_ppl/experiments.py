"""Former home of section IV's experiments, kept so that old imports work: they live in
:mod:`lgssm_ppl.evaluation` (and the statistics in :mod:`lgssm_ppl.metrics`)."""
from lgssm_ppl.evaluation.control import control_costs, record_control
from lgssm_ppl.evaluation.episodes import corrupt_frames, load_episodes
from lgssm_ppl.evaluation.latent import LatentStructure, latent_structure, record_latent_structure
from lgssm_ppl.evaluation.ood import OODResult, ood_detection, record_ood
from lgssm_ppl.evaluation.prediction import (CONDITIONS, PredictionConfig, PredictionResult,
                                             record_prediction, run_prediction_experiment)
from lgssm_ppl.metrics import ConfidenceInterval, mean_ci, roc_auc

__all__ = ["ConfidenceInterval", "roc_auc", "mean_ci", "PredictionConfig", "PredictionResult",
           "CONDITIONS", "load_episodes", "corrupt_frames", "run_prediction_experiment",
           "LatentStructure", "latent_structure", "OODResult", "ood_detection", "control_costs",
           "record_prediction", "record_latent_structure", "record_ood", "record_control"]
