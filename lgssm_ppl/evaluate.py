"""Former home of ``lgssm evaluate``, kept so that old imports work: :mod:`lgssm_ppl.evaluation.evaluate`."""
from lgssm_ppl.evaluation.evaluate import (EVALUATE_FILES, LATENT_FILES, evaluate, headline_rows,
                                           headline_table, obstruction_options, run_experiments,
                                           select_episodes)

__all__ = ["evaluate", "run_experiments", "headline_rows", "headline_table", "obstruction_options",
           "select_episodes", "EVALUATE_FILES", "LATENT_FILES"]
