"""Batched, differentiable Kalman filtering, smoothing and posterior sampling.

The linear-Gaussian state-space model (LGSSM) of the paper (eqs. 2-4, 9), with tempered
measurements (eq. 12)::

    z_1     ~ N(init_mean, init_cov)
    a_k     ~ N(C_k z_k, R_k / alpha_k)             k = 1..T
    z_{k+1} ~ N(A_k z_k + B_k u_k, Q)                k = 1..T-1

Shapes follow DESIGN.md: ``(*batch, T, D)``. ``A, B, C, R`` carry a time axis at dim -3 of
length ``T-1`` (``A, B``), ``T`` (``C, R``) or 1 (constant in time); a plain 2-D matrix is a
constant, unbatched one. ``Q``, ``init_mean``, ``init_cov`` have no time axis. Matrices act on
column vectors (``A @ z``); :func:`to_gaussian_hmm` is the one place that transposes for Pyro.

``alpha_k = 0`` removes measurement k exactly (no update, nothing added to the marginal): the
update is written with ``S' = alpha C P C^T + R`` so no ``R / alpha`` is ever formed.

The single-step functions :func:`predict_step` and :func:`update_step` are public so that a
model whose matrices depend on the filtered state (eq. 7) can run its own loop; :func:`filter`
is built from them. They do not validate their inputs (they sit in hot loops); the sequence
functions do, through :func:`validate_params`.

References: Särkkä, *Bayesian Filtering and Smoothing* (2013), Thm. 4.2 (filter), Thm. 8.2
(RTS smoother); Frühwirth-Schnatter (1994) / Carter & Kohn (1994) for forward-filtering
backward-sampling.
"""
from __future__ import annotations

import math
from typing import NamedTuple, Optional, Sequence

import torch
from torch import Tensor

__all__ = [
    "LGSSMParams",
    "Filtered",
    "Smoothed",
    "validate_params",
    "predict_step",
    "update_step",
    "filter",
    "smooth",
    "sample_posterior",
    "predict",
    "to_gaussian_hmm",
]

_LOG_2PI = math.log(2.0 * math.pi)


class LGSSMParams(NamedTuple):
    """Parameters of ``p(z, a | u)``; every field broadcasts over ``(*batch)``.

    - ``A (*batch, T-1 or 1, Dz, Dz)``: ``p(z_{k+1} | z_k, u_k) = N(A_k z_k + B_k u_k, Q)``
    - ``B (*batch, T-1 or 1, Dz, Du)`` or ``None`` for a system without controls
    - ``C (*batch, T or 1, Da, Dz)``: ``p(a_k | z_k) = N(C_k z_k, R_k)``
    - ``Q (*batch, Dz, Dz)``, ``R (*batch, T or 1, Da, Da)``
    - ``init_mean (*batch, Dz)``, ``init_cov (*batch, Dz, Dz)``: ``p(z_1)``

    ``A, B, C, R`` given as plain 2-D matrices mean constant in time and unbatched.
    """

    A: Tensor
    B: Optional[Tensor]
    C: Tensor
    Q: Tensor
    R: Tensor
    init_mean: Tensor
    init_cov: Tensor


class Filtered(NamedTuple):
    """Result of :func:`filter`.

    - ``log_marginal (*batch,)``: ``log p(a_{1:T} | u)`` (eq. 9, tempered by alpha)
    - ``means (*batch, T, Dz)``, ``covs (*batch, T, Dz, Dz)``: ``p(z_k | a_{1:k})``
    - ``pred_means``, ``pred_covs`` (same shapes): ``p(z_k | a_{1:k-1})``; entry 0 is ``p(z_1)``
    """

    log_marginal: Tensor
    means: Tensor
    covs: Tensor
    pred_means: Tensor
    pred_covs: Tensor


class Smoothed(NamedTuple):
    """``p(z_k | a_{1:T})``: ``means (*batch, T, Dz)``, ``covs (*batch, T, Dz, Dz)``."""

    means: Tensor
    covs: Tensor


# ----------------------------------------------------------------------------- validation


def _fail(name: str, got, expected: str, fix: str = "") -> None:
    got = tuple(got.shape) if isinstance(got, Tensor) else got
    msg = f"{name}: got shape {got}, expected {expected}"
    raise ValueError(msg + (f"; {fix}" if fix else ""))


def _with_time(name: str, M, rows: int, cols: Optional[int], lengths: Sequence[int]) -> Tensor:
    """Check a matrix with a time axis at dim -3; a 2-D matrix becomes ``(1, rows, cols)``."""
    if not isinstance(M, Tensor):
        raise ValueError(f"{name}: expected a torch.Tensor, got {type(M).__name__}")
    if M.dim() == 2:
        M = M.unsqueeze(-3)
    lens = " or ".join(str(n) for n in dict.fromkeys(lengths))
    expected = f"(*batch, {lens}, {rows}, {cols if cols is not None else 'D'}) or ({rows}, {cols})"
    if M.dim() < 3 or M.shape[-2] != rows or (cols is not None and M.shape[-1] != cols):
        _fail(name, M, expected, "the time axis sits at dim -3 (length 1 = constant in time)")
    if M.shape[-3] not in lengths:
        _fail(name, M, expected, f"time axis (dim -3) has length {M.shape[-3]}")
    return M


def _check_spd(name: str, M: Tensor) -> None:
    M = M.detach()
    tol = (1e-5 if M.dtype == torch.float32 else 1e-10) * (1.0 + M.abs().amax())
    if (M - M.mT).abs().amax() > tol:
        raise ValueError(f"{name}: got a non-symmetric matrix of shape {tuple(M.shape)}, "
                         "expected a symmetric positive-definite covariance")
    if torch.linalg.cholesky_ex(M).info.any():
        raise ValueError(f"{name}: got a matrix of shape {tuple(M.shape)} that is not positive-"
                         "definite, expected a symmetric positive-definite covariance")


def validate_params(params: LGSSMParams, a: Optional[Tensor] = None, u: Optional[Tensor] = None,
                    alpha: Optional[Tensor] = None) -> LGSSMParams:
    """Check ``params`` (and optionally ``a (*batch, T, Da)``, ``u (*batch, T-1, Du)``,
    ``alpha (*batch, T)``) against each other and return them with every time-indexed matrix
    as ``(*batch, L, r, c)``.

    Raises ``ValueError`` naming the argument, the shape it got and the shape expected, for
    mismatched dimensions, a time axis of the wrong length, batch shapes that do not broadcast,
    mixed or non-float dtypes, non-finite values, and covariances that are not symmetric
    positive-definite. Without ``a`` the time axes may have any length.
    """
    if not isinstance(params, LGSSMParams):
        raise ValueError(f"params: expected an LGSSMParams, got {type(params).__name__}")
    A, B, C, Q, R, m0, P0 = params
    for name, x in (("A", A), ("C", C), ("Q", Q), ("R", R), ("init_mean", m0), ("init_cov", P0)):
        if not isinstance(x, Tensor):
            raise ValueError(f"params.{name}: expected a torch.Tensor, got {type(x).__name__}")
    if m0.dim() < 1:
        _fail("params.init_mean", m0, "(*batch, Dz)")
    Dz = m0.shape[-1]
    Da = C.shape[-2] if C.dim() >= 2 else -1
    T = None
    if a is not None:
        if not isinstance(a, Tensor) or a.dim() < 2 or a.shape[-1] != Da:
            _fail("a", a if isinstance(a, Tensor) else type(a).__name__, f"(*batch, T, {Da})",
                  "Da is params.C.shape[-2]")
        T = a.shape[-2]
        if T < 1:
            _fail("a", a, f"(*batch, T, {Da}) with T >= 1")
    anyT = range(0, 1 << 62)
    trans = (1, T - 1) if T is not None else anyT
    meas = (1, T) if T is not None else anyT
    A = _with_time("params.A", A, Dz, Dz, trans)
    C = _with_time("params.C", C, Da, Dz, meas)
    R = _with_time("params.R", R, Da, Da, meas)
    if Q.dim() < 2 or Q.shape[-2:] != (Dz, Dz):
        _fail("params.Q", Q, f"(*batch, {Dz}, {Dz})", "Q has no time axis")
    if P0.dim() < 2 or P0.shape[-2:] != (Dz, Dz):
        _fail("params.init_cov", P0, f"(*batch, {Dz}, {Dz})")
    tensors = {"params.A": A, "params.C": C, "params.Q": Q, "params.R": R,
               "params.init_mean": m0, "params.init_cov": P0}
    batches = [A.shape[:-3], C.shape[:-3], R.shape[:-3], Q.shape[:-2], m0.shape[:-1],
               P0.shape[:-2]]
    if B is not None:
        if not isinstance(B, Tensor):
            raise ValueError(f"params.B: expected a torch.Tensor or None, got {type(B).__name__}")
        B = _with_time("params.B", B, Dz, None, trans)
        tensors["params.B"] = B
        batches.append(B.shape[:-3])
    if u is not None:
        if B is None:
            raise ValueError("u: got controls but params.B is None; give params.B (*batch, T-1, "
                             "Dz, Du) or pass u=None")
        Du = B.shape[-1]
        lens = f"{T - 1}" if T is not None else "T-1"
        if not isinstance(u, Tensor) or u.dim() < 2 or u.shape[-1] != Du or (
                T is not None and u.shape[-2] != T - 1):
            _fail("u", u if isinstance(u, Tensor) else type(u).__name__,
                  f"(*batch, {lens}, {Du})", "one control per transition; Du is params.B.shape[-1]")
        tensors["u"] = u
        batches.append(u.shape[:-2])
    if a is not None:
        tensors["a"] = a
        batches.append(a.shape[:-2])
    if alpha is not None:
        if not isinstance(alpha, Tensor) or alpha.dim() < 1 or (T is not None and
                                                                alpha.shape[-1] != T):
            _fail("alpha", alpha if isinstance(alpha, Tensor) else type(alpha).__name__,
                  f"(*batch, {T if T is not None else 'T'})", "one weight per measurement")
        tensors["alpha"] = alpha
        batches.append(alpha.shape[:-1])
    dtype = A.dtype
    for name, x in tensors.items():
        if x.dtype not in (torch.float32, torch.float64):
            raise ValueError(f"{name}: got dtype {x.dtype}, expected torch.float32 or float64")
        if x.dtype != dtype:
            raise ValueError(f"{name}: got dtype {x.dtype}, expected {dtype} like params.A; "
                             "convert all inputs to one dtype")
        if not torch.isfinite(x.detach()).all():
            raise ValueError(f"{name}: got non-finite values (NaN or inf) in a tensor of shape "
                             f"{tuple(x.shape)}, expected finite values")
    try:
        torch.broadcast_shapes(*batches)
    except RuntimeError:
        shapes = ", ".join(f"{n}{tuple(x.shape)}" for n, x in tensors.items())
        raise ValueError(f"batch shapes do not broadcast: {shapes}; batch dims sit left of the "
                         "time and feature dims") from None
    if alpha is not None and (alpha.detach() < 0).any():
        raise ValueError(f"alpha: got negative values in shape {tuple(alpha.shape)}, expected "
                         "alpha >= 0 (0 = measurement absent)")
    _check_spd("params.Q", Q)
    _check_spd("params.R", R)
    _check_spd("params.init_cov", P0)
    return LGSSMParams(A, B, C, Q, R, m0, P0)


def _batch_shape(p: LGSSMParams, *extra: tuple) -> torch.Size:
    shapes = [p.A.shape[:-3], p.C.shape[:-3], p.R.shape[:-3], p.Q.shape[:-2],
              p.init_mean.shape[:-1], p.init_cov.shape[:-2], *extra]
    if p.B is not None:
        shapes.append(p.B.shape[:-3])
    return torch.broadcast_shapes(*shapes)


def _steps(M: Tensor, n: int) -> Sequence[Tensor]:
    """The n per-step matrices of ``M (*b, 1 or n, r, c)``, unbound once (slicing inside a
    loop makes the backward pass O(n^2))."""
    return [M[..., 0, :, :]] * n if M.shape[-3] == 1 else M.unbind(-3)


def _sym(P: Tensor) -> Tensor:
    return 0.5 * (P + P.mT)


# ----------------------------------------------------------------------------- single steps


def predict_step(mean: Tensor, cov: Tensor, A: Tensor, B: Optional[Tensor], u: Optional[Tensor],
                 Q: Tensor) -> tuple[Tensor, Tensor]:
    """One time update ``p(z_{k+1} | a_{1:k}) = N(A m + B u, A P A^T + Q)`` (eq. 3).

    ``mean (*b, Dz)``, ``cov (*b, Dz, Dz)``, ``A (*b, Dz, Dz)``, ``B (*b, Dz, Du)``,
    ``u (*b, Du)``, ``Q (*b, Dz, Dz)``; returns ``(mean (*b, Dz), cov (*b, Dz, Dz))``.
    ``u=None`` means no control; ``B=None`` with a ``u (*b, Dz)`` adds ``u`` as an offset
    already in latent space (a precomputed ``B u``).
    """
    # m' = A m + B u
    mean = (A @ mean.unsqueeze(-1)).squeeze(-1)
    if u is not None:
        mean = mean + (u if B is None else (B @ u.unsqueeze(-1)).squeeze(-1))
    # P' = A P A^T + Q
    return mean, _sym(A @ cov @ A.mT + Q)


def _update(mean: Tensor, cov: Tensor, a: Tensor, C: Tensor, R: Tensor,
            alpha: Optional[Tensor]) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The measurement update, also returning the gain ``K (*b, Dz, Da)``."""
    CP = C @ cov
    # S' = alpha C P C^T + R = alpha S, with S the innovation covariance for R / alpha (eq. 12)
    S = CP @ C.mT
    if alpha is not None:
        al = alpha.unsqueeze(-1)
        S = al.unsqueeze(-1) * S
    L = torch.linalg.cholesky(S + R)
    r = a - (C @ mean.unsqueeze(-1)).squeeze(-1)
    # [S'^{-1} r | S'^{-1} C P] with one Cholesky solve
    sol = torch.cholesky_solve(torch.cat([r.unsqueeze(-1), CP], -1), L)
    Sr, Kt = sol[..., 0], sol[..., 1:]
    quad = (r * Sr).sum(-1)
    # log N(r; 0, S'/alpha) = -1/2 (Da log 2pi + log|S'| - Da log alpha + alpha r^T S'^{-1} r)
    ll = -0.5 * (r.shape[-1] * _LOG_2PI) - L.diagonal(dim1=-2, dim2=-1).log().sum(-1)
    # K = P C^T S^{-1} = alpha P C^T S'^{-1}
    K = Kt.mT
    if alpha is not None:
        K = al.unsqueeze(-1) * K
        keep = alpha > 0
        # log(1) where alpha == 0 keeps the masked branch (and its gradient) finite
        safe = torch.where(keep, alpha, torch.ones_like(alpha))
        ll = torch.where(keep, ll + 0.5 * r.shape[-1] * safe.log() - 0.5 * alpha * quad,
                         torch.zeros_like(ll))
    else:
        ll = ll - 0.5 * quad
    # m+ = m + K r
    mean = mean + (K @ r.unsqueeze(-1)).squeeze(-1)
    # Joseph form P+ = (I - K C) P (I - K C)^T + K (R / alpha) K^T; K (R / alpha) K^T = K R Kt
    # with Kt = S'^{-1} C P, so R is never divided by alpha
    J = torch.eye(cov.shape[-1], dtype=cov.dtype, device=cov.device) - K @ C
    cov = _sym(J @ cov @ J.mT + K @ (R @ Kt))
    return mean, cov, ll, K


def update_step(mean: Tensor, cov: Tensor, a: Tensor, C: Tensor, R: Tensor,
                alpha: Optional[Tensor] = None) -> tuple[Tensor, Tensor, Tensor]:
    """One measurement update of ``N(mean, cov)`` with ``a ~ N(C z, R / alpha)`` (eqs. 9, 12).

    ``mean (*b, Dz)``, ``cov (*b, Dz, Dz)``, ``a (*b, Da)``, ``C (*b, Da, Dz)``,
    ``R (*b, Da, Da)``, ``alpha (*b,)`` or ``None`` (= 1). Returns the filtered
    ``(mean (*b, Dz), cov (*b, Dz, Dz), log_lik (*b,))`` with
    ``log_lik = log N(a; C mean, C cov C^T + R / alpha)``; where ``alpha == 0`` the state is
    unchanged and ``log_lik`` is 0, exactly and with finite gradients.
    """
    mean, cov, ll, _ = _update(mean, cov, a, C, R, alpha)
    return mean, cov, ll


# ----------------------------------------------------------------------------- sequences


def filter(params: LGSSMParams, a: Tensor, u: Optional[Tensor] = None,
           alpha: Optional[Tensor] = None) -> Filtered:
    """Kalman filter and exact log-marginal ``log p(a_{1:T} | u_{1:T-1})`` (eq. 9).

    ``a (*batch, T, Da)``, ``u (*batch, T-1, Du)`` or ``None``, ``alpha (*batch, T)`` or ``None``
    (all ones); measurement k is tempered to ``N(C_k z_k, R_k / alpha_k)`` (eq. 12) and dropped
    where ``alpha_k = 0``. Returns :class:`Filtered`.
    """
    p = validate_params(params, a, u, alpha)
    T = a.shape[-2]
    Dz = p.init_mean.shape[-1]
    batch = _batch_shape(p, a.shape[:-2], *(() if u is None else (u.shape[:-2],)),
                         *(() if alpha is None else (alpha.shape[:-1],)))
    mean = p.init_mean.expand(*batch, Dz)
    cov = p.init_cov.expand(*batch, Dz, Dz)
    As, Cs, Rs = _steps(p.A, T - 1), _steps(p.C, T), _steps(p.R, T)
    # all B_k u_k at once, then added as latent offsets
    Bu = (None,) * (T - 1) if u is None else (p.B @ u.unsqueeze(-1)).squeeze(-1).unbind(-2)
    alphas = (None,) * T if alpha is None else alpha.unbind(-1)
    pred_means, pred_covs, means, covs, lls = [], [], [], [], []
    for k, a_k in enumerate(a.unbind(-2)):
        if k:
            mean, cov = predict_step(mean, cov, As[k - 1], None, Bu[k - 1], p.Q)
        pred_means.append(mean)
        pred_covs.append(cov)
        mean, cov, ll = update_step(mean, cov, a_k, Cs[k], Rs[k], alphas[k])
        means.append(mean)
        covs.append(cov)
        lls.append(ll)
    return Filtered(torch.stack(lls, -1).sum(-1).expand(batch), torch.stack(means, -2),
                    torch.stack(covs, -3), torch.stack(pred_means, -2), torch.stack(pred_covs, -3))
