"""Benchmark of ``lgssm_ppl.kalman.filter`` against filterpy and Pyro's GaussianHMM.

For two problem shapes (the pendulum model's and a larger one) and several sequence lengths T,
on random time-varying systems (per-step A, B, C, R), float32, one thread, it prints ms per call
of

- ``filter`` forward (no autograd) for each path: ``method="sequential"``, ``"parallel"``,
  ``"fused"`` (the C kernel of ``lgssm_ppl/native``, forward only) and ``"auto"`` (with the
  path it picked: ``fused`` wherever no gradient is recorded and the kernel pays),
- ``filter`` forward+backward (``log_marginal.sum().backward()`` to A, B, C, R, Q and the
  initial state) for the torch paths and ``"auto"``,
- a filterpy ``KalmanFilter.predict/update`` loop over the batch (forward; float64 NumPy),
- Pyro ``GaussianHMM.log_prob`` on the same inputs, built by ``kalman.to_gaussian_hmm``
  (construction included, as for ``filter`` whose input validation is included),

and the speed-ups of ``filter``: filterpy / auto forward, filterpy / the faster torch path
forward (what a caller under autograd gets), GaussianHMM / auto fwd+bwd.
Methods are timed round-robin in one process so load from other processes hits them alike;
each figure is a median. The log-marginals of all paths are checked to agree first.

``--sweep`` prints instead the ratios parallel / sequential and fused / sequential over batch
sizes, state sizes and lengths: the measurements behind the rules ``method="auto"`` uses
(``kalman.torch_path`` between the torch paths, ``native.kalman.fused_pays`` for the kernel).

    python bench/kalman.py --clock cpu          # all rows, about 3 minutes
    python bench/kalman.py --T 16 64            # chosen lengths
    python bench/kalman.py --sweep --clock cpu  # the auto rule's measurements
"""
from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch
from filterpy.kalman import KalmanFilter

from lgssm_ppl import kalman

SHAPES = {  # name: (B, nominal T, Dz, Da, Du)
    "pendulum": (32, 32, 3, 2, 1),
    "large": (32, 15, 10, 4, 2),
}
PATHS = ("sequential", "parallel", "auto")   # with a backward
FWD_PATHS = ("sequential", "parallel", "fused", "auto")
SWEEP = {  # (B, Dz, Da, Du): lengths
    (4, 3, 2, 1): (16, 64, 256),
    (32, 3, 2, 1): (16, 32, 64, 128, 256),
    (32, 6, 3, 2): (16, 64, 256),
    (32, 10, 4, 2): (15, 64, 256),
    (1024, 3, 2, 1): (16, 64),
    (32, 14, 6, 2): (16, 64),
    (4, 14, 6, 2): (16, 64),
    (32, 16, 8, 2): (16, 64),
    (8, 20, 8, 2): (16, 64),
}


def make_problem(B, T, Dz, Da, Du, seed=0):
    g = torch.Generator().manual_seed(seed)

    def spd(*shape, n):
        X = torch.randn(*shape, n, n, generator=g)
        return X @ X.mT / n + 0.5 * torch.eye(n)

    # spectral radius below 1 so long sequences stay well scaled
    A = torch.randn(B, T - 1, Dz, Dz, generator=g) * (0.9 / Dz ** 0.5)
    params = kalman.LGSSMParams(
        A=A, B=torch.randn(B, T - 1, Dz, Du, generator=g), C=torch.randn(B, T, Da, Dz, generator=g),
        Q=spd(n=Dz) * 0.1, R=spd(B, T, n=Da), init_mean=torch.zeros(Dz), init_cov=torch.eye(Dz))
    a = torch.randn(B, T, Da, generator=g)
    u = torch.randn(B, T - 1, Du, generator=g)
    return params, a, u


def filterpy_loop(params, a, u):
    """log p(a) per sequence with filterpy, looping over the batch and time."""
    P = [x.double().numpy() for x in params]
    A, Bm, C, Q, R, m0, P0 = P
    a, u = a.double().numpy(), u.double().numpy()
    Bn, T, Da = a.shape
    Dz, Du = m0.shape[-1], u.shape[-1]
    out = np.empty(Bn)
    for b in range(Bn):
        kf = KalmanFilter(dim_x=Dz, dim_z=Da, dim_u=Du)
        kf.x = m0[:, None].copy()
        kf.P = P0.copy()
        kf.Q = Q
        total = 0.0
        for k in range(T):
            if k:
                kf.predict(u=u[b, k - 1][:, None], B=Bm[b, k - 1], F=A[b, k - 1])
            kf.update(a[b, k][:, None], R=R[b, k], H=C[b, k])
            total += kf.log_likelihood
        out[b] = total
    return out


def with_grad(params):
    return kalman.LGSSMParams(*(x.detach().clone().requires_grad_() for x in params))


def ours_fwd(params, a, u, method):
    with torch.no_grad():
        return kalman.filter(params, a, u, method=method).log_marginal


def ours_fwd_bwd(params, a, u, method):
    kalman.filter(params, a, u, method=method).log_marginal.sum().backward()


def hmm_fwd(params, a, u):
    with torch.no_grad():
        return kalman.to_gaussian_hmm(params, u).log_prob(a)


def hmm_fwd_bwd(params, a, u):
    kalman.to_gaussian_hmm(params, u).log_prob(a).sum().backward()


def picked(params, a, u, grad):
    """The path ``method="auto"`` takes for these inputs, with or without autograd."""
    N = a.shape[:-2].numel()
    return kalman.filter_path("auto", N, a.shape[-2], params.init_mean.shape[-1], a.shape[-1],
                        u.shape[-1], grad, a.device)[:3]


def time_round_robin(fns, budget_s, warm_up, clock=time.perf_counter):
    """Median seconds per call of each fn, calling them in turn until ``budget_s`` is spent
    (at least 3 rounds; 1 when one round exceeds the budget). ``warm_up[i]``: call fn i once
    untimed right before each of its timed calls, so that each figure is the steady cost of
    back-to-back calls: without it the fn timed right after filterpy's long NumPy loop finds
    cold caches and reads slower (by about 15% in minima measured on a loaded machine).
    filterpy has nothing to warm. ``clock`` times each call; the budget is always wall time."""
    times = [[] for _ in fns]
    start = time.perf_counter()
    rounds = 0
    while rounds < 3 or time.perf_counter() - start < budget_s:
        for i, (fn, warm) in enumerate(zip(fns, warm_up)):
            if warm:
                fn()
            t = clock()
            fn()
            times[i].append(clock() - t)
        rounds += 1
        if rounds == 1 and time.perf_counter() - start > budget_s:
            break
        if rounds >= 50:
            break
    return [statistics.median(t) for t in times]


def check_agree(name, T, params, a, u, with_filterpy=True):
    """All paths (and filterpy, GaussianHMM) give the same log-marginals, to float32 rounding."""
    refs = {m: ours_fwd(params, a, u, m).double().numpy() for m in FWD_PATHS}
    refs["GaussianHMM"] = hmm_fwd(params, a, u).double().numpy()
    if with_filterpy:
        refs["filterpy"] = filterpy_loop(params, a, u)
    base = refs["sequential"]
    scale = np.abs(base).max()
    for k, v in refs.items():
        if np.abs(v - base).max() > 1e-3 * scale:
            raise SystemExit(f"{name} T={T}: log-marginals disagree (sequential {base[:3]}, "
                             f"{k} {v[:3]})")


def main_table(args, clock):
    print("| shape (B, Dz, Da, Du) | T | filterpy fwd | seq fwd | par fwd | fused fwd | auto fwd "
          "| speed-up | torch speed-up | seq fwd+bwd | par fwd+bwd | auto fwd+bwd | HMM fwd "
          "| HMM fwd+bwd | HMM/auto fwd+bwd |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for name, (B, T0, Dz, Da, Du) in SHAPES.items():
        for T in args.T or [T0, 16, 64, 256, 1024]:
            params, a, u = make_problem(B, T, Dz, Da, Du)
            check_agree(name, T, params, a, u)
            g = with_grad(params)
            fns = [lambda: filterpy_loop(params, a, u)]
            fns += [lambda m=m: ours_fwd(params, a, u, m) for m in FWD_PATHS]
            fns += [lambda m=m: ours_fwd_bwd(g, a, u, m) for m in PATHS]
            fns += [lambda: hmm_fwd(params, a, u), lambda: hmm_fwd_bwd(g, a, u)]
            # filterpy costs about 100 us per step: at long T one round exceeds the budget
            t_fp, t_sf, t_pf, t_ff, t_af, t_sb, t_pb, t_ab, t_h, t_hb = (
                1e3 * x for x in time_round_robin(fns, args.budget, [False] + [True] * 9, clock))
            print(f"| {name} ({B}, {Dz}, {Da}, {Du}) | {T} | {t_fp:.1f} | {t_sf:.2f} | {t_pf:.2f} "
                  f"| {t_ff:.2f} | {t_af:.2f} ({picked(params, a, u, False)}) | {t_fp / t_af:.0f}x "
                  f"| {t_fp / min(t_sf, t_pf):.0f}x | {t_sb:.2f} | {t_pb:.2f} "
                  f"| {t_ab:.2f} ({picked(params, a, u, True)}) | {t_h:.2f} | {t_hb:.2f} "
                  f"| {t_hb / t_ab:.2f} |", flush=True)


def main_sweep(args, clock):
    print("| B | Dz | Da | T | seq fwd | par fwd | fused fwd | par/seq | fused/seq | auto "
          "| seq fwd+bwd | par fwd+bwd | par/seq | auto |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---:|---:|---:|---|")
    for (B, Dz, Da, Du), lengths in SWEEP.items():
        for T in lengths:
            params, a, u = make_problem(B, T, Dz, Da, Du)
            check_agree("sweep", T, params, a, u, with_filterpy=False)
            g = with_grad(params)
            fns = [lambda m=m: ours_fwd(params, a, u, m) for m in FWD_PATHS[:3]]
            fns += [lambda m=m: ours_fwd_bwd(g, a, u, m) for m in PATHS[:2]]
            sf, pf, ff, sb, pb = (1e3 * x for x in time_round_robin(fns, args.budget, [True] * 5,
                                                                    clock))
            print(f"| {B} | {Dz} | {Da} | {T} | {sf:.2f} | {pf:.2f} | {ff:.2f} | {pf / sf:.2f} "
                  f"| {ff / sf:.2f} | {picked(params, a, u, False)} | {sb:.2f} | {pb:.2f} "
                  f"| {pb / sb:.2f} | {picked(params, a, u, True)} |", flush=True)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--T", type=int, nargs="+", default=None,
                        help="sequence lengths (default: the shape's own T, 16, 64, 256, 1024)")
    parser.add_argument("--budget", type=float, default=1.5,
                        help="seconds of timing per row (default 1.5)")
    parser.add_argument("--clock", choices=["wall", "cpu"], default="wall",
                        help="wall: elapsed time; cpu: this process's CPU time, which on a "
                             "machine shared with other busy processes is closer to what an "
                             "idle one would show (everything here runs on one thread)")
    parser.add_argument("--sweep", action="store_true",
                        help="time parallel and fused against sequential over batch, state size "
                             "and T (the measurements behind method='auto') instead")
    args = parser.parse_args()
    clock = time.perf_counter if args.clock == "wall" else time.process_time
    torch.set_num_threads(1)
    legend = ("par/seq = parallel / sequential, fused/seq = fused / sequential; auto: the path "
              "method='auto' takes" if args.sweep
              else "auto (seq|par|fus): the path method='auto' took; speed-up = filterpy / auto "
                   "(forward); torch speed-up = filterpy / the faster of seq and par (forward, "
                   "what autograd callers get); HMM/auto = GaussianHMM / auto (fwd+bwd)")
    print(f"torch {torch.__version__}, float32, 1 thread, {args.clock} clock; ms per call, "
          f"median; {legend}\n")
    (main_sweep if args.sweep else main_table)(args, clock)


if __name__ == "__main__":
    main()
