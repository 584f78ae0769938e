"""Scores computed from numbers, not models: the tracking cost, ROC AUC, and a mean with its interval.

The ground floor of the evaluation: numpy and scipy only, no torch, nothing else of the library.

* :func:`tracking_cost` ``sum_k ||q_goal - q_k||^2`` (section IV-B) with :func:`cost_spec`,
  which says which ground-truth entries are the positions ``q``.
* :func:`roc_auc` of a score separating two classes (α: clean vs corrupted frames).
* :func:`mean_ci`: a sample mean with a Student-t or bootstrap interval.
* :func:`proportion_ci`: a count of successes (falls of 50 episodes) with its Wilson interval.
"""
from __future__ import annotations

import math
from typing import Mapping, NamedTuple, Optional, Sequence

import numpy as np
from scipy import stats as _sps

__all__ = ["ConfidenceInterval", "roc_auc", "mean_ci", "proportion_ci", "cost_spec",
           "tracking_cost"]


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


def proportion_ci(successes: int, trials: int, level: float = 0.95) -> ConfidenceInterval:
    """The share ``successes / trials`` with its Wilson score interval.

    ``(p̂ + z²/2n ± z √(p̂(1 − p̂)/n + z²/4n²)) / (1 + z²/n)``, ``z`` the normal quantile at
    ``(1 + level)/2``. Unlike the normal approximation it stays inside [0, 1] and is not empty
    at 0 of n (no episode fell: the interval still says how many could have), which is what a
    count such as "5 of 50 episodes fell" needs.
    """
    if not (isinstance(trials, (int, np.integer)) and trials >= 1):
        raise ValueError(f"proportion_ci needs trials >= 1, got {trials!r}")
    if not (isinstance(successes, (int, np.integer)) and 0 <= successes <= trials):
        raise ValueError(f"proportion_ci needs 0 <= successes <= trials ({trials}), got {successes!r}")
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    n, p = float(trials), successes / float(trials)
    z = float(_sps.norm.ppf(0.5 + level / 2.0))
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return ConfidenceInterval(np.float64(p), np.float64(max(0.0, centre - half)),
                              np.float64(min(1.0, centre + half)))


# --------------------------------------------------------------------------- tracking cost


def cost_spec(coordinates: Sequence[Mapping]) -> tuple[list[int], list[int]]:
    """Which ground-truth entries are the positions ``q`` of the tracking cost, and which of
    those are wrapped angles: ``(dims, periodic)`` as index lists into the state vector.

    ``coordinates``: one mapping per state entry with booleans ``position`` and ``periodic``
    (a task's ``Coordinate.to_dict()``, or a log's ``state_coordinates``). UR10: ``q2, q3``;
    pendulum: the angle, which is wrapped (an error across the wrap is the short way round,
    not 2 pi minus it)."""
    coords = list(coordinates)
    for c in coords:
        if not (isinstance(c, Mapping) and isinstance(c.get("position"), bool)
                and isinstance(c.get("periodic"), bool)):
            raise ValueError(f"cost_spec: expected one mapping per state entry with booleans "
                             f"'position' and 'periodic', got {c!r}")
    dims = [i for i, c in enumerate(coords) if c["position"]]
    return dims, [i for i in dims if coords[i]["periodic"]]


def tracking_cost(states, goal, dims: Optional[Sequence[int]] = None,
                  periodic: Sequence[int] = ()) -> np.ndarray:
    """Cumulative squared tracking error ``sum_k ||q_goal - q_k||^2`` (section IV-B).

    Args:
        states: ground truth ``(*b, K, Ds)`` (an episode's ``/state``, every logged frame).
        goal: ``(*b, Ds)`` goal state (same layout as ``states``).
        dims: state entries that make up ``q`` (default: all; see :func:`cost_spec`).
        periodic: entries (among ``dims``) that are angles wrapped to [-pi, pi); their error is
            taken the short way round.
    Returns:
        float64 ``(*b,)`` (a 0-d array for one episode; ``float()`` it).
    """
    states = np.asarray(states, dtype=np.float64)
    goal = np.asarray(goal, dtype=np.float64)
    if states.ndim < 2 or goal.shape[-1:] != states.shape[-1:]:
        raise ValueError(f"tracking_cost: states must be (*b, K, Ds) and goal (*b, Ds) with the "
                         f"same Ds, got {states.shape} and {goal.shape}")
    if not (np.isfinite(states).all() and np.isfinite(goal).all()):
        raise ValueError("tracking_cost: states and goal must be finite")
    dims = list(range(states.shape[-1])) if dims is None else list(dims)
    err = goal[..., None, :] - states
    for i in periodic:
        if i not in dims:
            raise ValueError(f"tracking_cost: periodic entry {i} is not among dims {dims}")
        err[..., i] = (err[..., i] + np.pi) % (2.0 * np.pi) - np.pi
    return np.square(err[..., dims]).sum((-2, -1))
