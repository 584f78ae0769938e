"""Novelty scores: the measurement weight ``alpha_k`` from a reconstruction error (eq. 13).

A NOVELTY plugin is a function ``score(L, L_train, max_alpha=MAX_ALPHA) -> alpha`` taking the
per-frame reconstruction errors ``L (*batch, T)`` (``||x_k - x_hat_k(a_k)||^2`` with ``a_k`` the
encoder mean) and the training-set mean ``L_train > 0``, and returning ``alpha (*batch, T)``
in ``(0, max_alpha]``, the power the measurement density is raised to (eq. 11), i.e. the
filter uses ``R_k = R / alpha_k`` (eq. 12).

- ``paper``: ``alpha_k = log(1 + L_train / L_k)`` (eq. 13); a frame as good as the training set
  average gets ``log 2``, a frame with a large error gets ``~ L_train / L_k -> 0``.
- ``released``: the authors' code scales ``R_k = alpha'_k R`` with
  ``alpha'_k = 10 log(1 + L_k / L_train)``; as the filter's weight that is
  ``alpha_k = 1 / alpha'_k``. A perfect reconstruction (``L_k -> 0``) would give an infinite
  weight under either score; ``max_alpha`` caps it.
"""
from __future__ import annotations

import torch
from torch import Tensor

from lgssm_ppl.plugins import NOVELTY

__all__ = ["MAX_ALPHA", "paper_score", "released_score"]

MAX_ALPHA = 1e3
"""Largest weight a frame can get: ``R_k >= R / 1000`` keeps the update well conditioned."""


def _check(L: Tensor, L_train: float) -> Tensor:
    L_train = float(L_train)
    if not L_train > 0:
        raise ValueError(f"L_train: got {L_train}, expected the positive mean reconstruction "
                         "error of the training set (calibrate the checkpoint first)")
    if not isinstance(L, Tensor) or not L.is_floating_point():
        raise ValueError(f"L: expected a float tensor of reconstruction errors (*batch, T), "
                         f"got {type(L).__name__ if not isinstance(L, Tensor) else L.dtype}")
    if not torch.isfinite(L).all() or (L < 0).any():
        raise ValueError("L: got negative or non-finite reconstruction errors, expected "
                         "finite values >= 0")
    return L


@NOVELTY.register("paper")
def paper_score(L: Tensor, L_train: float, max_alpha: float = MAX_ALPHA) -> Tensor:
    """``alpha_k = min(log(1 + L_train / L_k), max_alpha)`` (eq. 13)."""
    L = _check(L, L_train)
    # alpha = log(1 + L_train / L); L = 0 divides to inf, which the cap turns into max_alpha
    return torch.log1p(float(L_train) / L).clamp(max=max_alpha)


@NOVELTY.register("released")
def released_score(L: Tensor, L_train: float, max_alpha: float = MAX_ALPHA) -> Tensor:
    """``alpha_k = min(1 / (10 log(1 + L_k / L_train)), max_alpha)`` (released code)."""
    L = _check(L, L_train)
    # alpha' = 10 log(1 + L / L_train); R_k = alpha' R, i.e. alpha = 1 / alpha'
    return (1.0 / (10.0 * torch.log1p(L / float(L_train)))).clamp(max=max_alpha)
