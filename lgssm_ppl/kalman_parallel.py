"""The Kalman filter as a log-depth associative scan over time (Särkkä & García-Fernández 2021):
:func:`lgssm_ppl.kalman.filter`'s ``method="parallel"``.

2 log2(T) rounds of large batched operations instead of T rounds of small ones, at about twice
the arithmetic; it pays for long sequences of few, small states, most under autograd.
"""
from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor

from lgssm_ppl.kalman_ops import LOG_2PI, Run, batch_eye, check_info, flat, symmetrize

__all__ = ["forward_parallel"]


# The parallel filter (Särkkä & García-Fernández 2021, Sec. IV): step k is the element
# a_k = (A, b, C, eta, J) of the prior-free step
#     p(z_k | z_{k-1}, a_k) = N(A z_{k-1} + b, C),
#     p(a_k | z_{k-1}) ∝ exp(eta^T z_{k-1} - z_{k-1}^T J z_{k-1} / 2),
# and the filtered p(z_k | a_{1:k}) = N(b, C) of a_1 ⊗ ... ⊗ a_k, for the associative
#     a_i ⊗ a_j = (A_j M A_i, A_j M (b_i + C_i eta_j) + b_j, A_j M C_i A_j^T + C_j,
#                  A_i^T M^T (eta_j - J_j b_i) + eta_i, A_i^T M^T J_j A_i + J_i),
#     M = (I + C_i J_j)^{-1}.
# An element is stored as one (n, Dz, 3 Dz + 2) tensor [A | b | C | J | zeta], zeta = -eta,
# a prefix (which starts with the prior, so its A, J, zeta are 0) as [b | C] (n, Dz, Dz + 1).
# Tempering is folded into the measurement: N(a; C z, R / alpha) is, as a function of z,
# N(sqrt(alpha) a; sqrt(alpha) C z, R) times alpha^{Da/2}, so alpha = 0 makes C = 0 and the
# element an exact prediction (J = zeta = 0, so M = I).


def _combine(Ei: Tensor, Ej: Tensor) -> Tensor:
    """``Ei ⊗ Ej`` of two batches of elements ``(n, Dz, 3 Dz + 2)``, ``Ei`` the earlier.

    Parts are taken by ``split``, not by slicing: the backward of a slice fills a zero tensor
    of the whole, once per slice, which here cost as much as the arithmetic.
    """
    d = Ei.shape[-2]
    AbCi, Jzi = Ei.split([2 * d + 1, d + 1], -1)
    Abi, Ci = AbCi.split([d + 1, d], -1)
    Aj, bj, Cj, Jj, zj = Ej.split([d, 1, d, d, 1], -1)
    # X = M [A_i | b_i | C_i]
    X = torch.linalg.solve_ex(torch.baddbmm(batch_eye(d, Ei.shape[0], Ei), Ci, Jj), AbCi)[0]
    AXA, AXb, AXC = torch.bmm(Aj, X).split([d, 1, d], -1)
    # b = A_j M b_i + A_j M C_i eta_j + b_j
    b = torch.baddbmm(AXb + bj, AXC, zj, alpha=-1.0)
    C = torch.baddbmm(Cj, AXC, Aj.mT)
    # [J | zeta] = [J_i | zeta_i] + (M A_i)^T [J_j A_i | J_j b_i + zeta_j]
    JA, Jb = torch.bmm(Jj, Abi).split([d, 1], -1)
    Jz = torch.baddbmm(Jzi, X.split([d, d + 1], -1)[0].mT, torch.cat([JA, Jb + zj], -1))
    return torch.cat([AXA, b, C, Jz], -1)


def _combine_prefix(Pi: Tensor, Ej: Tensor) -> Tensor:
    """``Pi ⊗ Ej`` for prefixes ``Pi = [b | C] (n, Dz, Dz + 1)``: :func:`_combine` with
    ``A_i = J_i = zeta_i = 0``, that is a measurement update by ``(eta_j, J_j)`` followed by
    the prediction ``(A_j, b_j, C_j)``."""
    d = Pi.shape[-2]
    Aj, bj, Cj, Jj, zj = Ej.split([d, 1, d, d, 1], -1)
    # X = M [b_i | C_i]
    X = torch.linalg.solve_ex(torch.baddbmm(batch_eye(d, Pi.shape[0], Pi), Pi.split([1, d], -1)[1],
                                            Jj), Pi)[0]
    AXb, AXC = torch.bmm(Aj, X).split([1, d], -1)
    return torch.cat([torch.baddbmm(AXb + bj, AXC, zj, alpha=-1.0),
                      torch.baddbmm(Cj, AXC, Aj.mT)], -1)


def _prefix_scan(E: Tensor, N: int, n: int) -> Tensor:
    """All prefixes ``a_1 ⊗ ... ⊗ a_k`` of ``E (N * n, Dz, 3 Dz + 2)`` (N sequences of n
    elements, time-minor) as ``[b | C] (N * n, Dz, Dz + 1)``.

    The odd/even recursion of ``jax.lax.associative_scan`` (Blelloch 1990): combine
    neighbouring pairs, scan the n // 2 pairs (which gives the prefixes at odd positions),
    then one more combine each gives the even ones: 2n combines in 2 log2(n) rounds.
    """
    d, w = E.shape[-2:]
    if n == 1:
        return E.split([d, d + 1, d + 1], -1)[1]
    m = n // 2
    Ev = E.view(N, n, d, w)
    left, right = (Ev if n % 2 == 0 else Ev[:, :2 * m]).reshape(N * m, 2, d, w).unbind(1)
    odd = _prefix_scan(_combine(left, right), N, m).view(N, m, d, d + 1)
    # positions 0, 2, 4, ...: the first element's own [b | C], then prefix(2i - 1) ⊗ e_2i
    left = left.view(N, m, d, w)
    head, tail = left.split([1, m - 1], 1)
    if n % 2:
        tail = torch.cat([tail, Ev[:, -1:]], 1)
    k = tail.shape[1]
    evens = head.split([d, d + 1, d + 1], -1)[1]
    if k:
        pre = odd if k == m else odd.split([k, m - k], 1)[0]
        even = _combine_prefix(pre.reshape(N * k, d, d + 1), tail.reshape(N * k, d, w))
        evens = torch.cat([evens, even.view(N, k, d, d + 1)], 1)
    # interleave evens[0], odd[0], evens[1], odd[1], ...
    if n % 2:
        evens, last = evens.split([m, 1], 1)
        return torch.cat([torch.stack([evens, odd], 2).view(N, 2 * m, d, d + 1), last],
                         1).view(N * n, d, d + 1)
    return torch.stack([evens, odd], 2).view(N * n, d, d + 1)


def _sqrt_or_zero(alpha: Tensor) -> Tensor:
    """``sqrt(alpha)`` with a finite gradient (0) where ``alpha = 0``."""
    keep = alpha > 0
    return torch.where(keep, torch.where(keep, alpha, torch.ones_like(alpha)).sqrt(),
                       torch.zeros_like(alpha))


def forward_parallel(p, batch: torch.Size, a: Tensor, u: Optional[Tensor],
                      alpha: Optional[Tensor]) -> Run:
    """The filtered moments of validated :class:`~lgssm_ppl.kalman.LGSSMParams` ``p`` broadcast to
    ``batch``, by :func:`_prefix_scan` of all T elements at once, then the predictions and
    log-likelihood terms of all steps at once.

    Below float64 the scan runs in float64 and its results are cast back: in float32 the
    combined elements lose the information form's precision when a diffuse prior
    (``init_cov = 1e4 I``) meets long sequences (mean errors of the order of the means at
    T = 1000), where the sequential filter errs by 1e-2 and this one, so, by 1e-6."""
    if a.dtype == torch.float64:
        return _forward_parallel(p, batch, a, u, alpha)
    up = (lambda x: None if x is None else x.double())
    run = _forward_parallel(p._replace(**{k: up(v) for k, v in p._asdict().items()}), batch,
                            a.double(), up(u), up(alpha))
    return Run(run.batch, *(x.to(a.dtype) for x in run[1:]))


def _forward_parallel(p, batch: torch.Size, a: Tensor, u: Optional[Tensor],
                      alpha: Optional[Tensor]) -> Run:
    T, Dz, Da = a.shape[-2], p.init_mean.shape[-1], a.shape[-1]
    A, C, R = flat(p.A, batch, 3), flat(p.C, batch, 3), flat(p.R, batch, 3)
    N = A.shape[0]
    n = N * T
    Q, P0 = flat(p.Q, batch, 2), flat(p.init_cov, batch, 2)
    m0 = flat(p.init_mean, batch, 1).unsqueeze(-1)
    y = flat(a, batch, 2).unsqueeze(-1)  # (N, T, Da, 1)
    H = C.expand(N, T, Da, Dz)
    if alpha is not None:
        s = _sqrt_or_zero(flat(alpha, batch, 1))[..., None, None]
        H, y = s * C, s * y
    # step k's prior before its measurement, [Sigma | F | c]: N(F z_{k-1} + c, Sigma); the
    # first step has no predecessor (F = 0) and N(init_mean, init_cov)
    SFc = torch.cat([P0.unsqueeze(1), P0.new_zeros(()).expand(N, 1, Dz, Dz), m0.unsqueeze(1)], -1)
    if T > 1:
        Bu = (m0.new_zeros(()).expand(N, T - 1, Dz, 1) if u is None
              else flat(p.B @ u.unsqueeze(-1), batch, 3).expand(N, T - 1, Dz, 1))
        SFc = torch.cat([SFc, torch.cat([Q.unsqueeze(1).expand(N, T - 1, Dz, Dz),
                                         A.expand(N, T - 1, Dz, Dz), Bu], -1)], 1)
    SFc = SFc.reshape(n, Dz, 2 * Dz + 1)
    Sig, Fc = SFc.split([Dz, Dz + 1], -1)
    F, c = Fc.split([Dz, 1], -1)
    H, R, y = H.reshape(n, Da, Dz), R.expand(N, T, Da, Da).reshape(n, Da, Da), y.reshape(n, Da, 1)
    # the elements, with G = [H Sigma | H F | H c - a] and S = H Sigma H^T + R.
    # S is solved by LU, not Cholesky: for these many tiny matrices the triangular solves
    # (forward, and the backward of the factorisation) cost four to five times more
    G = torch.baddbmm(torch.nn.functional.pad(y, (2 * Dz, 0)), H, SFc, beta=-1.0)
    X, info = torch.linalg.solve_ex(torch.baddbmm(R, G.split([Dz, Dz + 1], -1)[0], H.mT), G)
    # with K = Sigma H^T S^{-1} = (S^{-1} H Sigma)^T, the rows of [H Sigma | H F]^T S^{-1}
    # [H F | H c - a] are K [H F | H c - a] and [J | zeta] = F^T H^T S^{-1} [H F | H c - a]
    XS, XFc = X.split([Dz, Dz + 1], -1)
    KG, Jz = torch.bmm(G.split([2 * Dz, 1], -1)[0].mT, XFc).split([Dz, Dz], -2)
    K = XS.mT
    # C = (I - K H) Sigma (I - K H)^T + K R K^T (Joseph form)
    IKH = torch.baddbmm(batch_eye(Dz, n, y), K, H, alpha=-1.0)
    Cel = torch.baddbmm(torch.bmm(torch.bmm(K, R), K.mT), torch.bmm(IKH, Sig), IKH.mT)
    # [A | b] = [F - K H F | c + K (a - H c)]
    filt = _prefix_scan(torch.cat([Fc - KG, Cel, Jz], -1), N, T).view(N, T, Dz, Dz + 1)
    # predictions m^-_k = F m_{k-1} + c, P^-_k = F P_{k-1} F^T + Sigma, all k at once
    prev = torch.cat([filt.new_zeros(()).expand(N, 1, Dz, Dz + 1), filt.split([T - 1, 1], 1)[0]],
                     1).reshape(n, Dz, Dz + 1)
    Fm, FP = torch.bmm(F, prev).split([1, Dz], -1)
    pm = Fm + c
    pP = torch.baddbmm(Sig, FP, F.mT)
    # log N(a; C m^-, C P^- C^T + R / alpha) from r = a - H m^-, S = H P^- H^T + R
    S = torch.baddbmm(R, torch.bmm(H, pP), H.mT)
    r = torch.baddbmm(y, H, pm, alpha=-1.0)
    Sr, info2 = torch.linalg.solve_ex(S, r)
    sign, logdet = torch.linalg.slogdet(S)
    ll = -0.5 * (Da * LOG_2PI + logdet + (r * Sr).sum((-2, -1))).view(N, T)
    if alpha is not None:
        al = flat(alpha, batch, 1)
        keep = al > 0
        # alpha^{Da/2} of the tempered normaliser; log(1) where alpha == 0 keeps the
        # discarded branch, and so its gradient, finite
        ll = torch.where(keep, ll + 0.5 * Da * torch.where(keep, al, torch.ones_like(al)).log(),
                         torch.zeros_like(ll))
    ll = ll.sum(-1)
    # one synchronisation for every failure: a singular or indefinite S, a non-finite result
    check_info(torch.stack([info.any(), info2.any(), (sign <= 0).any(),
                             ~torch.isfinite(ll).all()]), "filter (parallel)")
    ms, Ps = filt.split([1, Dz], -1)
    return Run(batch, ll, ms, symmetrize(Ps), pm.view(N, T, Dz, 1), symmetrize(pP).view(N, T, Dz, Dz))
