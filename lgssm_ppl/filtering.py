"""Whole sequences through the locally linear dynamics: the filter, its re-linearised passes
and the RTS smoother.

:func:`filter_sequential` runs :func:`lgssm_ppl.dynamics.filter_step` over the frames of a
window with the dynamics network in the loop (eqs. 3, 4, 7, 9, 12);
:func:`filter_relinearized` re-filters where frames were down-weighted, reading smoothed
instead of filtered means; :func:`smooth_sequential` is the RTS smoother of a filter's result.
"""
from __future__ import annotations

from typing import NamedTuple, Optional

import torch
from torch import Tensor

from lgssm_ppl import kalman
from lgssm_ppl.dynamics import (AlphaFn, DynamicsState, LinearGaussianDynamics, check_sequence,
                                filter_step)

__all__ = ["SequentialFiltered", "filter_sequential", "filter_relinearized", "smooth_sequential",
           "prior_ratio", "kept_share"]


class SequentialFiltered(NamedTuple):
    """Kalman filter run with the dynamics network (a superset of :class:`kalman.Filtered`).

    - ``log_marginal (*b,)``: ``log p(a_{1:T} | u)`` tempered by alpha (eqs. 9, 12)
    - ``means, pred_means (*b, T, Dz)``, ``covs, pred_covs (*b, T, Dz, Dz)``: ``p(z_k | a_{1:k})``
      and ``p(z_k | a_{1:k-1})``
    - ``A (*b, T-1, Dz, Dz)``, ``B (*b, T-1, Dz, Du)``, ``C (*b, T, Da, Dz)``: the matrices used
    - ``state``: :class:`DynamicsState` after the last measurement
    - ``alpha (*b, T)``: the weights the filter used where an ``alpha_fn`` chose them frame by
      frame (:func:`filter_sequential`), else ``None``
    """

    log_marginal: Tensor
    means: Tensor
    covs: Tensor
    pred_means: Tensor
    pred_covs: Tensor
    A: Tensor
    B: Tensor
    C: Tensor
    state: DynamicsState
    alpha: Optional[Tensor] = None



def filter_sequential(dynamics: LinearGaussianDynamics, a: Tensor, u: Tensor,
                      alpha: Optional[Tensor] = None,
                      alpha_fn: Optional[AlphaFn] = None,
                      lin_means: Optional[Tensor] = None) -> SequentialFiltered:
    """Kalman filter with the dynamics network in the loop (eqs. 3, 4, 7, 9, 12): :func:`filter_step`
    over the frames.

    ``a (*b, T, Da)``, ``u (*b, T-1, Du)``, ``alpha (*b, T)`` or ``None`` (all ones; 0 drops a
    measurement exactly). Works for every plugin; for ``gru_filtered`` it is the only way.
    ``alpha_fn`` (:data:`AlphaFn`) re-weights each frame from its one-step prediction, e.g. the
    innovation gate of :mod:`lgssm_ppl.novelty`; the weights it chose are returned in ``alpha``.
    ``lin_means (*b, T, Dz)``: the points the dynamics network reads instead of the filtered
    means (frame k's matrices from ``lin_means[..., k-1, :]``; :func:`filter_relinearized`).
    """
    batch = check_sequence(dynamics, a, u, alpha)
    if lin_means is not None and lin_means.shape[-2:] != (a.shape[-2], dynamics.z_dim):
        raise ValueError(f"filter_sequential: lin_means must be (*b, T={a.shape[-2]}, "
                         f"Dz={dynamics.z_dim}), got {tuple(lin_means.shape)}")
    Dz = dynamics.z_dim
    a = a.expand(*batch, *a.shape[-2:])
    u = u.expand(*batch, *u.shape[-2:])
    noise = dynamics.Q.to(a.dtype), dynamics.R.to(a.dtype)
    a_steps, u_steps = a.unbind(-2), u.unbind(-2)
    alphas = (None,) * len(a_steps) if alpha is None else alpha.expand(*batch, -1).unbind(-1)
    out = {k: [] for k in ("means", "covs", "pred_means", "pred_covs", "ll", "A", "B", "C")}
    state, used = None, []

    def record(*args):
        used.append(alpha_fn(*args).expand(batch))
        return used[-1]

    for k, a_k in enumerate(a_steps):
        state = filter_step(dynamics, state, a_k, u_steps[k - 1] if k else None, alphas[k], noise,
                            None if alpha_fn is None else record,
                            None if lin_means is None or not k else lin_means[..., k - 1, :])
        if k:
            out["A"].append(state.A.expand(*batch, Dz, Dz))
            out["B"].append(state.B.expand(*batch, *state.B.shape[-2:]))
            out["pred_means"].append(state.pred_mean)
            out["pred_covs"].append(state.pred_cov)
        else:  # frame 0 is predicted by the prior N(init_mean, init_cov)
            out["pred_means"].append(dynamics.init_mean.to(a.dtype).expand(*batch, Dz))
            out["pred_covs"].append(dynamics.init_cov.to(a.dtype).expand(*batch, Dz, Dz))
        out["C"].append(state.C.expand(*batch, *state.C.shape[-2:]))
        out["means"].append(state.mean)
        out["covs"].append(state.cov)
        out["ll"].append(state.log_lik)

    def stack(key: str, dim: int, empty: tuple) -> Tensor:
        # T = 1 has no transitions: an empty (*b, 0, ...) stack
        return torch.stack(out[key], dim) if out[key] else a.new_zeros(empty)

    Du = dynamics.u_dim
    return SequentialFiltered(torch.stack(out["ll"], -1).sum(-1), stack("means", -2, ()),
                              stack("covs", -3, ()), stack("pred_means", -2, ()),
                              stack("pred_covs", -3, ()), stack("A", -3, (*batch, 0, Dz, Dz)),
                              stack("B", -3, (*batch, 0, Dz, Du)), stack("C", -3, ()),
                              DynamicsState(state.h, a_steps[-1]),
                              torch.stack(used, -1) if used else None)


def prior_ratio(pred_cov: Tensor, C: Tensor, R: Tensor) -> Tensor:
    """``lambda (*b,)``: the largest eigenvalue of ``L^{-1} C P^- C^T L^{-T}`` (``R = L L^T``),
    how many times the measurement noise the prediction's spread is along the measurement
    direction it is least sure of (``~ 10^3`` at frame 1 under a wide prior, ``~ 1`` once the
    filter has settled)."""
    L = torch.linalg.cholesky(R)
    X = torch.linalg.solve_triangular(L, C @ pred_cov @ C.mT, upper=False)
    M = torch.linalg.solve_triangular(L, X.mT, upper=False)
    return torch.linalg.eigvalsh(0.5 * (M + M.mT))[..., -1].clamp(min=0.0)


def kept_share(alpha: Tensor, pred_cov: Tensor, C: Tensor, R: Tensor) -> Tensor:
    """The share of its full (``alpha = 1``) correction a frame filtered with ``R / alpha``
    keeps along the prediction's widest measurement direction:
    ``alpha (1 + lambda) / (1 + alpha lambda)``, ``lambda`` the :func:`prior_ratio` (1 at
    ``alpha = 1``, 0 at 0, near 1 for any ``alpha >> 1 / lambda``)."""
    a = alpha.clamp(0.0, 1.0)
    lam = prior_ratio(pred_cov, C, R).to(a.dtype)
    return a * (1.0 + lam) / (1.0 + a * lam)


def filter_relinearized(dynamics: LinearGaussianDynamics, a: Tensor, u: Tensor,
                        alpha: Optional[Tensor] = None, alpha_fn: Optional[AlphaFn] = None,
                        passes: int = 1, damping: float = 0.0,
                        tol: float = 0.0, by_share: bool = False) -> SequentialFiltered:
    """:func:`filter_sequential`, then up to ``passes`` re-filterings in which the dynamics
    network reads, at each down-weighted frame, the smoothed mean instead of the filtered one.

    The matrices of ``gru_filtered`` dynamics (eq. 7) come from the filtered mean
    ``z_{k|k}``. Where ``alpha_k`` is small that mean is only the prediction from the frames
    before, e.g. a pendulum's velocity unknown after one frame, so the network picks the
    matrices of the wrong place and the whole start goes astray, though later frames tell where
    the system was. Each pass smooths the last one (RTS, :func:`smooth_sequential`) and filters
    again from the points ``alpha_k z_{k|k} + (1 - alpha_k) z_{k|1:T}`` (re-linearising
    where a frame was skipped, as an iterated Kalman smoother does; clamped to [0, 1]). Frames
    with ``alpha = 1`` keep the point the model was trained with, so a window with every
    ``alpha = 1`` filters exactly as :func:`filter_sequential`. The weights are the first
    pass's (an ``alpha_fn`` gates once) and are returned in ``alpha``. Dynamics whose matrices
    do not read the latent (``constant``, ``gru_measurement``) give the plain filter.

    Undamped (``damping = 0``), the passes need not converge: the points of one pass move the
    next pass's smoothed means, and they can oscillate. ``damping`` moves the points only part
    of the way each pass,
    ``lin <- damping * lin + (1 - damping) * (alpha z_{k|k} + (1 - alpha) z_{k|1:T})``
    (starting from the plain filter's means), so that the passes settle on one fixed point
    (measurements: docs/design/relinearization.md). ``tol > 0`` stops once no point moved by
    more than ``tol`` in a pass.

    Args:
        passes: the most re-filterings (0: the plain filter).
        damping: in [0, 1); 0 puts the points at the blend itself each pass.
        tol: >= 0; 0 always runs ``passes``.
        by_share: blend by the share of its correction each frame kept (:func:`kept_share`)
            instead of ``alpha``: for weights chosen as that share (NOVELTY ``combined_share``),
            where a small ``alpha`` early in a window still keeps most of the correction.
    """
    if type(passes) is not int or passes < 0:
        raise ValueError(f"filter_relinearized: passes must be an int >= 0, got {passes!r}")
    if not (isinstance(damping, (int, float)) and 0.0 <= damping < 1.0):
        raise ValueError(f"filter_relinearized: damping must be in [0, 1), got {damping!r}")
    if not (isinstance(tol, (int, float)) and tol >= 0.0):
        raise ValueError(f"filter_relinearized: tol must be >= 0, got {tol!r}")
    post = filter_sequential(dynamics, a, u, alpha, alpha_fn)
    used = post.alpha if post.alpha is not None else alpha
    if used is None or not passes or not dynamics.reads_latent:
        return post
    batch = post.means.shape[:-2]
    used = used.expand(*batch, a.shape[-2])
    w = used.clamp(0.0, 1.0).unsqueeze(-1).to(post.means.dtype)
    if by_share:  # a weight on R that leaves a wide prediction's correction whole used the frame
        w = kept_share(w.squeeze(-1), post.pred_covs, post.C,
                       dynamics.R.to(w.dtype)).unsqueeze(-1)
    if bool((w == 1).all()):
        return post
    u = u.expand(*batch, *u.shape[-2:])
    lin = post.means
    for _ in range(passes):
        smoothed = smooth_sequential(dynamics, post, u)
        new = w * post.means + (1.0 - w) * smoothed.means
        new = new if not damping else damping * lin + (1.0 - damping) * new
        moved = float((new - lin).detach().abs().max())
        lin = new
        post = filter_sequential(dynamics, a, u, used, None, lin)
        if moved <= tol:
            break
    return post._replace(alpha=used)


def smooth_sequential(dynamics: LinearGaussianDynamics, filtered: SequentialFiltered,
                      u: Tensor) -> kalman.Smoothed:
    """RTS smoother ``p(z_k | a_{1:T}, u)`` (Särkkä Thm. 8.2) of a :func:`filter_sequential`
    result, with the matrices that filter chose."""
    params = dynamics.params(filtered.A, filtered.B, filtered.C)
    return kalman.smooth(params, kalman.Filtered(*filtered[:5]), u)
