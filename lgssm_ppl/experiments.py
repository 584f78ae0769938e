"""Section IV's experiments, computed from logged episodes and a trained model.

* Prediction (IV-A1 / IV-B1): filter ``n_init`` initial frames, some corrupted, roll the latent
  state out ``horizon`` steps with the logged controls, decode, and compare with the logged
  ground-truth frames; per-step image MSE with α, without α, and from a clean initialisation.
* Latent structure (IV-A): RTS-smoothed latents with their ground-truth states, predicted
  latents from clean and obstructed initialisations, and measurement means with the
  covariances ``R_k = R / α_k`` the filter uses (eq. 12).
* OOD detection: the ROC AUC of α separating clean frames from noisy, obstructed and dropped
  ones, per corruption type.
* Control (IV-B): tracking costs of closed-loop control logs, per trial, occlusion class and
  with/without α.

Statistics helpers (:func:`roc_auc`, :func:`mean_ci`) are pure numpy/scipy.
"""
from __future__ import annotations

import math
from typing import NamedTuple, Sequence

import numpy as np
from scipy import stats as _sps

__all__ = [
    "ConfidenceInterval",
    "roc_auc",
    "mean_ci",
]


class ConfidenceInterval(NamedTuple):
    """A sample mean with a two-sided confidence interval ``[low, high]``; arrays share a shape."""

    mean: np.ndarray
    low: np.ndarray
    high: np.ndarray


def roc_auc(positive, negative) -> float:
    """Area under the ROC curve of a score that should be larger for ``positive`` samples.

    ``AUC = P(s⁺ > s⁻) + ½ P(s⁺ = s⁻)`` over independent draws, computed from the Mann–Whitney
    statistic ``U = R⁺ − n⁺(n⁺ + 1)/2`` with ``R⁺`` the sum of the positives' mid-ranks in the
    pooled sample, so ties count one half; ``AUC = U / (n⁺ n⁻)``. O(n log n).

    Args:
        positive: scores of the positive class, any shape (flattened), finite.
        negative: scores of the negative class, any shape (flattened), finite.

    Returns:
        AUC in [0, 1]; 1 means every positive outscores every negative.
    """
    pos = np.asarray(positive, dtype=np.float64).ravel()
    neg = np.asarray(negative, dtype=np.float64).ravel()
    for name, v in (("positive", pos), ("negative", neg)):
        if v.size == 0:
            raise ValueError(f"roc_auc needs at least one {name} score, got none")
        if not np.all(np.isfinite(v)):
            raise ValueError(f"roc_auc got {int((~np.isfinite(v)).sum())} non-finite {name} scores")
    ranks = _sps.rankdata(np.concatenate([pos, neg]))  # mid-ranks: ties share their mean rank
    u = ranks[: pos.size].sum() - pos.size * (pos.size + 1) / 2.0
    return float(u / (pos.size * neg.size))


def mean_ci(
    samples,
    level: float = 0.95,
    method: str = "t",
    n_boot: int = 4000,
    seed: int = 0,
) -> ConfidenceInterval:
    """Mean over axis 0 with a two-sided confidence interval.

    ``method="t"``: Student-t interval ``x̄ ± t_{(1+level)/2, n-1} · s / √n`` with ``s`` the
    sample standard deviation (ddof 1). ``method="bootstrap"``: percentile bootstrap, the
    ``(1-level)/2`` and ``(1+level)/2`` quantiles of the means of ``n_boot`` resamples drawn
    with replacement (seeded, so reports are reproducible).

    Args:
        samples: ``(N, *shape)`` independent samples (e.g. episodes x prediction steps), N >= 2.
        level: confidence level in (0, 1).
        method: "t" or "bootstrap".
        n_boot: bootstrap resamples.
        seed: bootstrap seed.

    Returns:
        :class:`ConfidenceInterval` of arrays of shape ``shape``.
    """
    x = np.asarray(samples, dtype=np.float64)
    if x.ndim == 0 or x.shape[0] < 2:
        raise ValueError(f"mean_ci needs at least 2 samples along axis 0, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError("mean_ci got non-finite samples")
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    n = x.shape[0]
    mean = x.mean(axis=0)
    if method == "t":
        half = _sps.t.ppf(0.5 + level / 2.0, df=n - 1) * x.std(axis=0, ddof=1) / math.sqrt(n)
        return ConfidenceInterval(mean, mean - half, mean + half)
    if method == "bootstrap":
        rng = np.random.default_rng(seed)
        means = np.empty((n_boot, *x.shape[1:]))
        # chunks keep the (chunk, N, *shape) gather small for long per-step arrays
        for start in range(0, n_boot, 256):
            idx = rng.integers(0, n, size=(min(256, n_boot - start), n))
            means[start : start + idx.shape[0]] = x[idx].mean(axis=1)
        low, high = np.quantile(means, [0.5 - level / 2.0, 0.5 + level / 2.0], axis=0)
        return ConfidenceInterval(mean, low, high)
    raise ValueError(f"unknown confidence-interval method {method!r}; use 't' or 'bootstrap'")
