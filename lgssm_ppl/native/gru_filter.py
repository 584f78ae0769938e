"""``log p(a | u)`` of the ``gru_filtered`` dynamics' Kalman filter with its gradient, in C.

The training step's prior term (eq. 9) runs the filter with the GRU in the loop: T rounds of
some 60 small torch operations forward and as many backward, bound by dispatch. Here one
kernel call runs the whole window's forward pass (``gru_filter_body.h``), recording the filtered
moments and hidden states, and one more runs the analytic adjoint backwards in time,
recomputing each frame from that tape. Arithmetic is double whatever the storage type. The
batch is split over ``torch.get_num_threads()`` threads (ctypes releases the GIL).

Callers hand plain tensors (:func:`log_marginal`); :mod:`lgssm_ppl.training.fast_step` collects
them from a :class:`~lgssm_ppl.dynamics.GRUFilteredDynamics`.
"""
from __future__ import annotations

import concurrent.futures
import os
from typing import Optional, Sequence

import torch
from torch import Tensor

from lgssm_ppl import native
from lgssm_ppl.kalman_ops import not_pd_error

__all__ = ["log_marginal", "unusable"]

_pool: Optional[concurrent.futures.ThreadPoolExecutor] = None


def _forget_pool() -> None:
    """A forked child has none of the parent's threads: it starts its own pool."""
    global _pool
    _pool = None


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_pool)


def unusable(tensors: Sequence[Optional[Tensor]]) -> Optional[str]:
    """Why the kernel cannot take these tensors, or None where it can."""
    lib = native.library()
    if lib is None:
        return f"the C kernel is unavailable: {native.unavailable_reason()}"
    for x in tensors:
        if x is not None and x.device.type != "cpu":
            return f"it runs on the CPU and the inputs are on {x.device}"
        if x is not None and x.dtype not in (torch.float32, torch.float64):
            return f"it takes float32 or float64 tensors, got {x.dtype}"
    if torch._C._are_functorch_transforms_active():
        return "a torch.func transform is active"
    return None


def _chunks(N: int) -> list[tuple[int, int]]:
    parts = max(1, min(torch.get_num_threads(), N // 4 or 1))
    edges = [round(i * N / parts) for i in range(parts + 1)]
    return [(lo, hi) for lo, hi in zip(edges, edges[1:]) if hi > lo]


def _run(calls) -> list:
    """Run the zero-argument callables, on the thread pool where there is more than one."""
    global _pool
    if len(calls) == 1:
        return [calls[0]()]
    if _pool is None:
        _pool = concurrent.futures.ThreadPoolExecutor(max_workers=max(2, torch.get_num_threads()))
    return [f.result() for f in [_pool.submit(c) for c in calls]]


def _ptr(x: Optional[Tensor], offset: int = 0) -> Optional[int]:
    return None if x is None or x.numel() == 0 else x.data_ptr() + 8 * offset


def _laid(weights: Sequence[Tensor]) -> list[Tensor]:
    """The 17 weight arguments of the kernel, double and contiguous, transposes included."""
    Wih, bih, Whh, bhh, Wl, bl, x0, Ab, Bb, Cb, Q, R, m0, P0 = (
        w.detach().to(torch.float64).contiguous() for w in weights)
    return [Wih, Wih.t().contiguous(), bih, Whh, Whh.t().contiguous(), bhh, Wl,
            Wl.t().contiguous(), bl, x0, Ab, Bb, Cb, Q, R, m0, P0]


def _failed(code: int, T: int) -> Exception:
    if code < 0:
        return MemoryError("gru_filter: the kernel could not allocate its work space")
    n, k = divmod(code - 1, T)
    return not_pd_error(f"filter (gru_filter kernel: sequence {n} of the batch, frame {k})")


class _Marginal(torch.autograd.Function):
    @staticmethod
    def forward(ctx, a, u, alpha, *weights):
        N, T, Da = a.shape
        Dz, Du, H, K = weights[10].shape[-1], u.shape[-1], weights[2].shape[-1], weights[4].shape[0]
        lib = native.library()
        a64, u64 = a.detach().double().contiguous(), u.detach().double().contiguous()
        al64 = None if alpha is None else alpha.detach().double().contiguous()
        laid = _laid(weights)
        ll = torch.empty(N, dtype=torch.float64)
        ms, Ps, hs, gates = (torch.empty(N, T, *s, dtype=torch.float64)
                             for s in ((Dz,), (Dz, Dz), (H,), (4 * H + K,)))

        def call(lo, hi):
            return lib.gru_filter_fwd(
                hi - lo, T, Dz, Da, Du, H, K, _ptr(a64, lo * T * Da), _ptr(u64, lo * (T - 1) * Du),
                _ptr(al64, lo * T), *(_ptr(w) for w in laid), _ptr(ll, lo),
                _ptr(ms, lo * T * Dz), _ptr(Ps, lo * T * Dz * Dz), _ptr(hs, lo * T * H),
                _ptr(gates, lo * T * (4 * H + K)))

        for code in _run([lambda lo=lo, hi=hi: call(lo, hi) for lo, hi in _chunks(N)]):
            if code:
                raise _failed(code, T)
        ctx.save_for_backward(a64, u64, al64, ms, Ps, hs, gates)
        ctx.laid, ctx.dims = laid, (N, T, Dz, Da, Du, H, K)
        ctx.dtypes = [a.dtype, u.dtype] + [w.dtype for w in weights]
        return ll.to(a.dtype)

    @staticmethod
    def backward(ctx, g):
        a64, u64, al64, ms, Ps, hs, gates = ctx.saved_tensors
        N, T, Dz, Da, Du, H, K = ctx.dims
        lib, laid = native.library(), ctx.laid
        g64 = g.detach().double().contiguous()
        da, du = torch.empty_like(a64), torch.zeros_like(u64)
        dgi, dgh = torch.empty(N, T, 3 * H, dtype=torch.float64), torch.empty(N, T, 3 * H, dtype=torch.float64)
        dl = torch.empty(N, T, K, dtype=torch.float64)
        # x0, the bases, Q, R, m0, P0: summed over the sequences in C
        shapes = [laid[i].shape for i in (9, 10, 11, 12, 13, 14, 15, 16)]
        chunks = _chunks(N)
        grads = [[torch.zeros(s, dtype=torch.float64) for s in shapes] for _ in chunks]

        def call(lo, hi, gs):
            return lib.gru_filter_bwd(
                hi - lo, T, Dz, Da, Du, H, K, _ptr(a64, lo * T * Da), _ptr(u64, lo * (T - 1) * Du),
                _ptr(al64, lo * T), *(_ptr(w) for w in laid), _ptr(ms, lo * T * Dz),
                _ptr(Ps, lo * T * Dz * Dz), _ptr(hs, lo * T * H), _ptr(gates, lo * T * (4 * H + K)),
                _ptr(g64, lo), _ptr(da, lo * T * Da), _ptr(du, lo * (T - 1) * Du),
                _ptr(dgi, lo * T * 3 * H), _ptr(dgh, lo * T * 3 * H), _ptr(dl, lo * T * K),
                *(_ptr(x) for x in gs))

        calls = [lambda lo=lo, hi=hi, gs=gs: call(lo, hi, gs) for (lo, hi), gs in zip(chunks, grads)]
        for code in _run(calls):
            if code:
                raise _failed(code, T)
        rest = [sum(parts) for parts in zip(*grads)]
        # the GRU's weight gradients: outer products of the adjoints with the cells' inputs
        # (x_0 the learned input; x_k = [m_{k-1|k-1}, u_{k-1}]; h = 0 before frame 0)
        x = torch.cat([laid[9].expand(N, 1, -1), torch.cat([ms[:, :-1], u64], -1)], 1)
        gru = [dgi.reshape(-1, 3 * H).T @ x.reshape(-1, Dz + Du), dgi.sum((0, 1)),
               dgh[:, 1:].reshape(-1, 3 * H).T @ hs[:, :-1].reshape(-1, H), dgh.sum((0, 1)),
               dl.reshape(-1, K).T @ hs.reshape(-1, H), dl.sum((0, 1))]
        total = gru + rest
        dtypes = ctx.dtypes
        out = [da.to(dtypes[0]) if ctx.needs_input_grad[0] else None,
               du.to(dtypes[1]) if ctx.needs_input_grad[1] else None, None]
        for i, gw in enumerate(total):
            out.append(gw.to(dtypes[2 + i]) if ctx.needs_input_grad[3 + i] else None)
        return tuple(out)


def log_marginal(a: Tensor, u: Tensor, alpha: Optional[Tensor], weights: Sequence[Tensor]) -> Tensor:
    """``log p(a | u)`` per sequence ``(N,)`` for ``a (N, T, Da)``, ``u (N, T-1, Du)``,
    ``alpha (N, T)`` or None (all ones), differentiable in ``a``, ``u`` and the weights.

    ``weights``: ``W_ih (3H, Dz+Du), b_ih, W_hh (3H, H), b_hh, W_l (K, H), b_l``, the learned
    initial input ``(Dz+Du,)``, the bases ``A (K, Dz, Dz), B (K, Dz, Du), C (K, Da, Dz)``,
    ``Q (Dz, Dz), R (Da, Da)``, ``init_mean (Dz,), init_cov (Dz, Dz)``. ``alpha`` takes no
    gradient. Raises :class:`~lgssm_ppl.kalman_ops.NotPDError` where ``alpha C P C^T + R`` has
    no Cholesky factor."""
    return _Marginal.apply(a, u, alpha, *weights)
