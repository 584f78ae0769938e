"""The fused C kernel's side of :func:`lgssm_ppl.kalman.filter` (``method="fused"``): whether it
can run and pays, and the call that hands it strided memory.

The whole forward pass runs in one call of ``kernels.c``: the sequential path's maths with every
small product written out, in double precision whatever the storage type. It has no backward,
so it serves calls that record no gradient (control, evaluation, replay); under autograd
``auto`` takes the torch paths.
"""
from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor

from lgssm_ppl import native
from lgssm_ppl.kalman_ops import Run, flat, not_pd_error

__all__ = ["fused_unusable", "fused_pays", "forward_fused"]


def fused_unusable(device: torch.device, Dz: int, Da: int, Du: int, grad: bool) -> Optional[str]:
    """Why the fused kernel cannot run this call, or None where it can."""
    if grad:
        return ("it has no derivatives and this call records gradients (autograd, forward-mode "
                "AD or a torch.func transform)")
    if device.type != "cpu":
        return f"it runs on the CPU and the inputs are on {device}"
    lib = native.library()
    if lib is None:
        return f"the C kernel is unavailable: {native.unavailable_reason()}"
    # kernels.c's KF_MAX: its work arrays live on the stack
    if max(Dz, Da, Du) > lib.kf_max_dim():
        return f"it handles dimensions up to {lib.kf_max_dim()}, got Dz={Dz}, Da={Da}, Du={Du}"
    return None


def fused_pays(N: int, Dz: int) -> bool:
    """Whether the fused kernel beats the torch paths (one CPU thread, ``bench/kalman.py
    --sweep``). Its loops cost about 3 ns x N Dz^3 per step; a torch step costs ~45 µs of
    dispatch plus arithmetic that batched BLAS does faster for large matrices. So it wins at
    every size measured with Dz <= 12 (N from 1 to 4096), and for larger states while
    N Dz^3 stays small (Dz = 14 at N = 4, not at N = 32; Dz = 20 loses at N = 8)."""
    return Dz <= 12 or N * Dz ** 3 <= 40_000


def _strided(x: Tensor, batch: torch.Size, event: int, timed: bool) -> tuple[Tensor, int, int]:
    """``x (*b, *event)`` broadcast to ``batch`` and flattened to ``(N, *event)``, with the
    dims after its batch (and time, where ``timed``) axis contiguous, and the element strides
    of its batch and time axes (0 where broadcast or of length 1)."""
    x = flat(x, batch, event)
    if x.numel():
        if not x[(0,) * (2 if timed else 1)].is_contiguous():
            x = x.contiguous()
    sn = x.stride(0) if x.shape[0] > 1 else 0
    sk = x.stride(1) if timed and x.shape[1] > 1 else 0
    return x, sn, sk


def forward_fused(p, batch: torch.Size, a: Tensor, u: Optional[Tensor],
                  alpha: Optional[Tensor]) -> Run:
    """The filter of validated :class:`~lgssm_ppl.kalman.LGSSMParams` ``p`` broadcast to
    ``batch`` in one kernel call; a ``ValueError`` names the sequence and step where it failed."""
    T, Dz, Da = a.shape[-2], p.init_mean.shape[-1], a.shape[-1]
    N = batch.numel()
    dtype = a.dtype
    A, sAn, sAk = _strided(p.A, batch, 3, True)
    C, sCn, sCk = _strided(p.C, batch, 3, True)
    R, sRn, sRk = _strided(p.R, batch, 3, True)
    Q, sQn, _ = _strided(p.Q, batch, 2, False)
    m0, smn, _ = _strided(p.init_mean, batch, 1, False)
    P0, sPn, _ = _strided(p.init_cov, batch, 2, False)
    aa, san, sak = _strided(a, batch, 2, True)
    Du, B, sBn, sBk, uu, sun, suk = 0, None, 0, 0, None, 0, 0
    if u is not None:
        Du = u.shape[-1]
        B, sBn, sBk = _strided(p.B, batch, 3, True)
        uu, sun, suk = _strided(u, batch, 2, True)
    al, sln, slk = None, 0, 0
    if alpha is not None:
        al, sln, slk = _strided(alpha, batch, 1, True)
    ll = torch.empty(N, dtype=dtype)
    ms, pm = torch.empty(N, T, Dz, 1, dtype=dtype), torch.empty(N, T, Dz, 1, dtype=dtype)
    Ps, pP = torch.empty(N, T, Dz, Dz, dtype=dtype), torch.empty(N, T, Dz, Dz, dtype=dtype)

    def ptr(x):
        return None if x is None or x.numel() == 0 else x.data_ptr()

    kernel = native.library().kf_forward_f64 if dtype == torch.float64 else \
        native.library().kf_forward_f32
    failed = kernel(N, T, Dz, Da, Du, ptr(A), sAn, sAk, ptr(B), sBn, sBk, ptr(uu), sun, suk,
                    ptr(C), sCn, sCk, ptr(R), sRn, sRk, ptr(Q), sQn, ptr(m0), smn, ptr(P0), sPn,
                    ptr(aa), san, sak, ptr(al), sln, slk, ptr(ll), ptr(ms), ptr(Ps), ptr(pm),
                    ptr(pP))
    if failed:
        n, k = divmod(failed - 1, T)
        raise not_pd_error(f"filter (fused: sequence {n} of the flattened batch, step {k})")
    return Run(batch, ll, ms, Ps, pm, pP)


