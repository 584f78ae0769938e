"""Tests of lgssm_ppl.kalman against filterpy, a dense joint Gaussian, Pyro's GaussianHMM,
finite differences and Monte Carlo."""
import math
import os

import numpy as np
import pytest
import torch
from filterpy.kalman import KalmanFilter

from lgssm_ppl import kalman
from lgssm_ppl.kalman import LGSSMParams

BATCH_SHAPES = [(), (4,), (3, 2)]
F64 = torch.float64
# the paths of kalman.filter ("auto" picks one); "fused" (the C kernel) has no backward
METHODS = ["sequential", "parallel", "fused"]
GRAD_METHODS = ["sequential", "parallel"]


def spd(*shape, n, dtype=F64, g=None, scale=1.0):
    X = torch.randn(*shape, n, n, dtype=dtype, generator=g)
    return scale * (X @ X.mT / n + 0.5 * torch.eye(n, dtype=dtype))


def system(batch=(), T=6, Dz=3, Da=2, Du=2, dtype=F64, seed=0, controls=True):
    """A random time-varying system with controls and per-step R_k."""
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, dtype=dtype, generator=g)  # noqa: E731
    p = LGSSMParams(A=r(*batch, T - 1, Dz, Dz) * 0.6,
                    B=r(*batch, T - 1, Dz, Du) if controls else None,
                    C=r(*batch, T, Da, Dz), Q=spd(*batch, n=Dz, dtype=dtype, g=g, scale=0.3),
                    R=spd(*batch, T, n=Da, dtype=dtype, g=g), init_mean=r(*batch, Dz),
                    init_cov=spd(*batch, n=Dz, dtype=dtype, g=g))
    a = r(*batch, T, Da)
    u = r(*batch, T - 1, Du) if controls else None
    return p, a, u


def flat_items(batch, *xs):
    """Per-sequence slices of batched tensors."""
    n = math.prod(batch)
    return [[None if x is None else x.reshape(n, *x.shape[len(batch):])[i] for x in xs]
            for i in range(n)]


def filterpy_run(p, a, u):
    """filterpy filter + RTS smoother on one unbatched sequence (u may be None)."""
    T, Da = a.shape
    Dz = p.init_mean.shape[-1]
    Du = 1 if u is None else u.shape[-1]
    kf = KalmanFilter(dim_x=Dz, dim_z=Da, dim_u=Du)
    kf.x = p.init_mean.numpy()[:, None].copy()
    kf.P = p.init_cov.numpy().copy()
    kf.Q = p.Q.numpy()
    ll, xs, Ps, xp, Pp = 0.0, [], [], [], []
    for k in range(T):
        if k:
            ctrl = {} if u is None else dict(u=u[k - 1].numpy()[:, None], B=p.B[k - 1].numpy())
            kf.predict(F=p.A[k - 1].numpy(), **ctrl)
        xp.append(kf.x[:, 0].copy())
        Pp.append(kf.P.copy())
        kf.update(a[k].numpy()[:, None], R=p.R[k].numpy(), H=p.C[k].numpy())
        ll += kf.log_likelihood
        xs.append(kf.x.copy())
        Ps.append(kf.P.copy())
    # filterpy's Fs[k] is the transition into step k
    Fs = [np.eye(Dz)] + [x.numpy() for x in p.A]
    xs_s, Ps_s, _, _ = kf.rts_smoother(np.array(xs), np.array(Ps), Fs, [p.Q.numpy()] * T)
    return ll, np.array(xs)[..., 0], np.array(Ps), np.array(xp), np.array(Pp), xs_s[..., 0], Ps_s


def dense(p, a, u, alpha=None):
    """log p(a) and the smoothed moments from the joint Gaussian of (z_{1:T}, a_{1:T}), built
    directly; measurements with alpha == 0 are left out, the others get R / alpha."""
    T, Da = a.shape
    Dz = p.init_mean.shape[-1]
    # z = c + M w, w = (w_1 ~ N(0, P0), w_2.. ~ N(0, Q))
    c = [p.init_mean]
    for k in range(T - 1):
        c.append(p.A[k] @ c[-1] + (0 if u is None else p.B[k] @ u[k]))
    c = torch.cat(c)
    M = torch.zeros(T * Dz, T * Dz, dtype=F64)
    for i in range(T):
        Phi = torch.eye(Dz, dtype=F64)
        for j in range(i, -1, -1):
            M[i * Dz:(i + 1) * Dz, j * Dz:(j + 1) * Dz] = Phi
            if j:
                Phi = Phi @ p.A[j - 1]
    W = torch.block_diag(p.init_cov, *[p.Q] * (T - 1))
    Szz = M @ W @ M.T
    alpha = torch.ones(T, dtype=F64) if alpha is None else alpha
    keep = [k for k in range(T) if alpha[k] > 0]
    Cb = torch.zeros(len(keep) * Da, T * Dz, dtype=F64)
    for i, k in enumerate(keep):
        Cb[i * Da:(i + 1) * Da, k * Dz:(k + 1) * Dz] = p.C[k]
    Rb = torch.block_diag(*[p.R[k] / alpha[k] for k in keep])
    Saa = Cb @ Szz @ Cb.T + Rb
    av = a[keep].reshape(-1)
    logp = torch.distributions.MultivariateNormal(Cb @ c, Saa).log_prob(av)
    gain = torch.linalg.solve(Saa, Cb @ Szz).T
    mean = (c + gain @ (av - Cb @ c)).reshape(T, Dz)
    cov = Szz - gain @ Cb @ Szz
    covs = torch.stack([cov[k * Dz:(k + 1) * Dz, k * Dz:(k + 1) * Dz] for k in range(T)])
    return logp, mean, covs


# ----------------------------------------------------------------------------- references


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("batch_shape", BATCH_SHAPES, ids=str)
def test_filter_matches_filterpy(batch_shape, method):
    p, a, u = system(batch_shape)
    f = kalman.filter(p, a, u, method=method)
    assert f.log_marginal.shape == batch_shape
    assert f.means.shape == (*batch_shape, 6, 3) and f.covs.shape == (*batch_shape, 6, 3, 3)
    items = flat_items(batch_shape, *p, a, u, f.log_marginal, f.means, f.covs, f.pred_means,
                       f.pred_covs)
    for A, B, C, Q, R, m0, P0, a_i, u_i, ll, ms, Ps, pm, pP in items:
        ref = filterpy_run(LGSSMParams(A, B, C, Q, R, m0, P0), a_i, u_i)
        for ours, theirs in zip((ll, ms, Ps, pm, pP), ref[:5]):
            np.testing.assert_allclose(ours.numpy(), theirs, rtol=1e-8, atol=1e-10)


def test_smoother_matches_filterpy_rts():
    # filterpy's rts_smoother ignores controls, so compare with u = 0
    p, a, u = system((3,))
    u = torch.zeros_like(u)
    s = kalman.smooth(p, kalman.filter(p, a, u), u)
    for A, B, C, Q, R, m0, P0, a_i, u_i, ms, Ps in flat_items((3,), *p, a, u, *s):
        ref = filterpy_run(LGSSMParams(A, B, C, Q, R, m0, P0), a_i, u_i)
        np.testing.assert_allclose(ms.numpy(), ref[5], rtol=1e-8, atol=1e-10)
        np.testing.assert_allclose(Ps.numpy(), ref[6], rtol=1e-8, atol=1e-10)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("batch_shape", BATCH_SHAPES, ids=str)
def test_log_marginal_and_smoother_match_dense_gaussian(batch_shape, method):
    p, a, u = system(batch_shape, seed=1)
    f = kalman.filter(p, a, u, method=method)
    s = kalman.smooth(p, f, u)
    for *q, a_i, u_i, ll, ms, Ps in flat_items(batch_shape, *p, a, u, f.log_marginal, *s):
        logp, mean, covs = dense(LGSSMParams(*q), a_i, u_i)
        torch.testing.assert_close(ll, logp, rtol=1e-9, atol=1e-9)
        torch.testing.assert_close(ms, mean, rtol=1e-8, atol=1e-9)
        torch.testing.assert_close(Ps, covs, rtol=1e-8, atol=1e-9)


@pytest.mark.parametrize("batch_shape", BATCH_SHAPES, ids=str)
def test_log_marginal_matches_pyro_gaussian_hmm(batch_shape):
    p, a, u = system(batch_shape, seed=2)
    # constant matrices: the case a GaussianHMM with fixed parameters covers
    const = p._replace(A=p.A[..., :1, :, :], B=p.B[..., :1, :, :], C=p.C[..., :1, :, :],
                       R=p.R[..., :1, :, :])
    hmm = kalman.to_gaussian_hmm(const, u)
    assert hmm.batch_shape == batch_shape and hmm.event_shape == (6, 2)
    torch.testing.assert_close(hmm.log_prob(a), kalman.filter(const, a, u).log_marginal,
                               rtol=1e-9, atol=1e-9)
    # and time-varying ones (Pyro takes a time axis on its matrices too)
    torch.testing.assert_close(kalman.to_gaussian_hmm(p, u).log_prob(a),
                               kalman.filter(p, a, u).log_marginal, rtol=1e-9, atol=1e-9)


def test_gaussian_hmm_without_controls_needs_length():
    p, a, _ = system(T=5, controls=False)
    const = p._replace(A=p.A[0], C=p.C[0], R=p.R[0])
    hmm = kalman.to_gaussian_hmm(const, T=5)
    torch.testing.assert_close(hmm.log_prob(a), kalman.filter(const, a).log_marginal)


@pytest.mark.parametrize("controls", [True, False], ids=["u", "no u"])
@pytest.mark.parametrize("T", [1, 2, 5, 13, 32])
def test_parallel_filter_matches_filterpy_at_any_length(T, controls):
    # the odd/even scan has its own code for odd lengths, for a pair, and for one step
    p, a, u = system((2,), T=T, seed=20 + T, controls=controls)
    p = p._replace(A=p.A * 0.5)  # stable over 32 steps
    f = kalman.filter(p, a, u, method="parallel")
    for A, B, C, Q, R, m0, P0, a_i, u_i, *ours in flat_items((2,), *p, a, u, *f):
        ref = filterpy_run(LGSSMParams(A, B, C, Q, R, m0, P0), a_i, u_i)
        for x, theirs in zip(ours, ref[:5]):
            np.testing.assert_allclose(x.numpy(), theirs, rtol=1e-8, atol=1e-10)


@pytest.mark.parametrize("T", [1, 3, 4, 7, 16])
@pytest.mark.parametrize("batch_shape", BATCH_SHAPES, ids=str)
def test_parallel_equals_sequential(batch_shape, T):
    p, a, u = system(batch_shape, T=T, seed=30 + T)
    alpha = torch.rand(*batch_shape, T, dtype=F64) * 2
    alpha[..., ::3] = 0.0
    for al in (None, alpha):
        f = kalman.filter(p, a, u, al, method="sequential")
        g = kalman.filter(p, a, u, al, method="parallel")
        for x, y in zip(f, g):
            torch.testing.assert_close(x, y, rtol=1e-10, atol=1e-10)


def test_parallel_equals_sequential_float32():
    # measured: relative log-marginal differences below 2e-7, means 2e-6, covariances 5e-7
    p, a, u = system((16,), T=200, dtype=torch.float32, seed=40)
    p = p._replace(A=p.A * 0.5)
    alpha = torch.rand(16, 200)
    alpha[:, ::7] = 0.0
    f = kalman.filter(p, a, u, alpha, method="sequential")
    g = kalman.filter(p, a, u, alpha, method="parallel")
    torch.testing.assert_close(g.log_marginal, f.log_marginal, rtol=2e-6, atol=0)
    for x, y in zip(g[1:], f[1:]):
        torch.testing.assert_close(x, y, rtol=1e-5, atol=2e-5)


def test_auto_picks_the_faster_path():
    # the decisions bench/kalman.py measured: parallel for long sequences of small states
    # (sooner with gradients), sequential for the larger state at any length
    pick = kalman.torch_path
    assert pick("auto", 32, 1024, 3, grad=False) == "parallel"
    assert pick("auto", 32, 32, 3, grad=False) == "sequential"
    assert pick("auto", 32, 64, 3, grad=True) == "parallel"
    assert pick("auto", 32, 16, 3, grad=True) == "sequential"
    assert pick("auto", 32, 1024, 10, grad=True) == "sequential"
    assert pick("auto", 4, 256, 3, grad=False) == "parallel"
    assert pick("sequential", 1, 10 ** 6, 1, grad=True) == "sequential"
    # and "auto" runs exactly that path where the fused kernel does not take the call
    p, a, u = system((4,), T=300, seed=41)
    p = LGSSMParams(*(x.clone().requires_grad_() for x in p._replace(A=p.A * 0.5)))
    for x, y in zip(kalman.filter(p, a, u), kalman.filter(p, a, u, method="parallel")):
        assert torch.equal(x, y)


def test_auto_takes_the_fused_kernel_without_gradients(monkeypatch):
    path = kalman.filter_path
    cpu = torch.device("cpu")
    assert path("auto", 32, 32, 3, 2, 1, False, cpu) == "fused"
    assert path("auto", 32, 16, 3, 2, 1, True, cpu) == "sequential"   # autograd records
    assert path("auto", 32, 1024, 3, 2, 1, True, cpu) == "parallel"
    assert path("auto", 4096, 256, 3, 2, 1, False, cpu) == "fused"
    assert path("auto", 32, 256, 16, 8, 2, False, cpu) == "sequential"  # BLAS wins
    assert path("auto", 4, 256, 14, 6, 2, False, cpu) == "fused"
    assert path("auto", 1, 16, 40, 2, 1, False, cpu) == "sequential"   # over kernels.c's 32
    assert path("sequential", 32, 32, 3, 2, 1, False, cpu) == "sequential"
    p, a, u = system((4,), seed=42)
    for x, y in zip(kalman.filter(p, a, u), kalman.filter(p, a, u, method="fused")):
        assert torch.equal(x, y)
    # the fused path refuses what it cannot do, naming the reason and the way out
    with pytest.raises(ValueError, match="method='fused': it has no derivatives"):
        kalman.filter(p._replace(A=p.A.clone().requires_grad_()), a, u, method="fused")
    with pytest.raises(ValueError, match=r"dimensions up to 32, got Dz=40"):
        path("fused", 1, 4, 40, 2, 1, False, cpu)
    with pytest.raises(ValueError, match="runs on the CPU"):
        path("fused", 1, 4, 3, 2, 1, False, torch.device("meta"))


# torch's first forward-mode AD call scripts its jvp decompositions, with torch's own warning
@pytest.mark.filterwarnings("ignore:`torch.jit.script` is deprecated:DeprecationWarning")
def test_forward_mode_ad_is_not_taken_by_the_fused_kernel():
    """Dual tensors do not require grad, yet carry tangents the kernel would drop: auto must
    take a torch path and give the directional derivative finite differences give."""
    import torch.autograd.forward_ad as fwAD

    p, a, u = system((2,), seed=43)
    da = torch.randn_like(a)
    with fwAD.dual_level():
        ll = kalman.filter(p, fwAD.make_dual(a, da), u).log_marginal
        tangent = fwAD.unpack_dual(ll).tangent
    assert tangent is not None
    h = 1e-6
    fd = (kalman.filter(p, a + h * da, u).log_marginal
          - kalman.filter(p, a - h * da, u).log_marginal) / (2 * h)
    torch.testing.assert_close(tangent, fd, rtol=1e-6, atol=1e-6)


def test_unknown_method_raises():
    p, a, u = system()
    with pytest.raises(ValueError, match=r"method: got 'scan', expected one of 'auto', "
                                         r"'sequential', 'parallel', 'fused'"):
        kalman.filter(p, a, u, method="scan")


# ----------------------------------------------------------------------------- tempering


@pytest.mark.parametrize("method", METHODS)
def test_alpha_zero_equals_dropping_the_measurement(method):
    p, a, u = system(T=6, seed=3)
    alpha = torch.tensor([1.0, 0.0, 0.5, 1.0, 0.0, 2.0], dtype=F64)
    f = kalman.filter(p, a, u, alpha, method=method)
    logp, mean, covs = dense(p, a, u, alpha)
    torch.testing.assert_close(f.log_marginal, logp, rtol=1e-9, atol=1e-9)
    s = kalman.smooth(p, f, u)
    torch.testing.assert_close(s.means, mean, rtol=1e-8, atol=1e-9)
    torch.testing.assert_close(s.covs, covs, rtol=1e-8, atol=1e-9)
    # an absent measurement leaves the prediction untouched, exactly
    for k in (1, 4):
        assert torch.equal(f.means[k], f.pred_means[k]) and torch.equal(f.covs[k], f.pred_covs[k])
    # changing an absent measurement changes nothing
    a2 = a.clone()
    a2[1] += 100.0
    torch.testing.assert_close(kalman.filter(p, a2, u, alpha, method=method).log_marginal,
                               f.log_marginal)


@pytest.mark.parametrize("method", METHODS)
def test_alpha_one_equals_no_alpha(method):
    p, a, u = system((4,), seed=4)
    f1 = kalman.filter(p, a, u, torch.ones(4, 6, dtype=F64), method=method)
    f0 = kalman.filter(p, a, u, method=method)
    for x, y in zip(f1, f0):
        torch.testing.assert_close(x, y, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("dtype", [torch.float32, F64], ids=str)
def test_tiny_alpha_is_finite_and_tends_to_dropping(dtype, method):
    p, a, u = system((2,), dtype=dtype, seed=5)
    grad = method != "fused"  # the fused kernel has no backward
    leaves = LGSSMParams(*(x.clone().requires_grad_(grad) for x in p))
    alpha = torch.ones(2, 6, dtype=dtype)
    alpha[:, 2] = 1e-8
    f = kalman.filter(leaves, a, u, alpha, method=method)
    assert torch.isfinite(f.log_marginal).all()
    if grad:
        f.log_marginal.sum().backward()
        assert all(torch.isfinite(x.grad).all() for x in leaves)
    alpha[:, 2] = 0.0
    g = kalman.filter(p, a, u, alpha, method=method)
    tol = 1e-5 if dtype == torch.float32 else 1e-6
    torch.testing.assert_close(f.means.detach(), g.means, rtol=tol, atol=tol)
    if dtype == F64:  # and it is the exact tempered density
        alpha[:, 2] = 1e-8
        for *q, a_i, u_i, al, ll in flat_items((2,), *p, a, u, alpha, f.log_marginal.detach()):
            torch.testing.assert_close(ll, dense(LGSSMParams(*q), a_i, u_i, al)[0], rtol=1e-9,
                                       atol=1e-8)
    # the tempered density differs from the dropped one by about the Gaussian normaliser of
    # R / alpha, -Da/2 log(2 pi / alpha) - 1/2 log|R|, which alpha -> 0 sends to -inf
    R2 = p.R[:, 2]
    const = -0.5 * (2 * math.log(2 * math.pi / 1e-8) + torch.logdet(R2.double()))
    torch.testing.assert_close((f.log_marginal - g.log_marginal).double(), const, rtol=1e-4,
                               atol=1e-3)


@pytest.mark.parametrize("method", GRAD_METHODS)
def test_alpha_zero_gradients_are_finite(method):
    p, a, u = system((3,), seed=6)
    leaves = LGSSMParams(*(x.clone().requires_grad_() for x in p))
    a = a.clone().requires_grad_()
    alpha = torch.rand(3, 6, dtype=F64).requires_grad_()
    with torch.no_grad():
        alpha[:, 0] = 0
        alpha[1, 3] = 0
    f = kalman.filter(leaves, a, u, alpha, method=method)
    (f.log_marginal.sum() + f.means.sum() + f.covs.sum()).backward()
    for x in (*leaves, a, alpha):
        assert torch.isfinite(x.grad).all()
    # an absent measurement influences nothing
    assert torch.equal(a.grad[:, 0], torch.zeros(3, 2, dtype=F64))
    assert torch.equal(a.grad[1, 3], torch.zeros(2, dtype=F64))


def test_update_step_alpha_zero_is_exact():
    p, a, u = system((4,), seed=7)
    m, P = p.init_mean, p.init_cov
    alpha = torch.tensor([0.0, 1.0, 0.0, 0.3], dtype=F64)
    m1, P1, ll = kalman.update_step(m, P, a[:, 0], p.C[:, 0], p.R[:, 0], alpha)
    assert ll.shape == (4,)
    assert torch.equal(m1[[0, 2]], m[[0, 2]]) and torch.equal(ll[[0, 2]], torch.zeros(2, dtype=F64))
    torch.testing.assert_close(P1[[0, 2]], P[[0, 2]], rtol=1e-15, atol=0)
    # log_lik = log N(a; C m, C P C^T + R / alpha)
    S = p.C[:, 0] @ P @ p.C[:, 0].mT + p.R[:, 0] / alpha[3]
    ref = torch.distributions.MultivariateNormal(
        (p.C[:, 0] @ m.unsqueeze(-1)).squeeze(-1), S).log_prob(a[:, 0])
    torch.testing.assert_close(ll[3], ref[3])


# ----------------------------------------------------------------------------- numerics


@pytest.mark.parametrize("method", METHODS)
def test_large_covariances_float32_match_float64(method):
    p, a, u = system((4,), seed=8)
    p = p._replace(init_cov=1e4 * torch.eye(3, dtype=F64).expand(4, 3, 3),
                   Q=p.Q * 1e3)
    f64 = kalman.filter(p, a * 100, u)
    p32 = LGSSMParams(*(x.float() for x in p))
    f32 = kalman.filter(p32, (a * 100).float(), u.float(), method=method)
    for x in f32:
        assert torch.isfinite(x).all()
    torch.testing.assert_close(f32.log_marginal.double(), f64.log_marginal, rtol=1e-4, atol=1e-2)
    torch.testing.assert_close(f32.means.double(), f64.means, rtol=1e-3, atol=1e-2)
    # covariances stay symmetric positive semi-definite
    assert torch.equal(f32.covs, f32.covs.mT)
    assert (torch.linalg.eigvalsh(f32.covs.double()) > -1e-3).all()


@pytest.mark.parametrize("method", GRAD_METHODS)
def test_gradcheck_log_marginal_and_smoother(method):
    p, a, u = system(T=4, Dz=2, Da=1, Du=1, seed=9)
    alpha = torch.tensor([1.0, 0.5, 0.0, 2.0], dtype=F64)

    def fn(A, B, C, Q, R, m0, P0, a, u, al):
        sym = lambda M: M @ M.mT  # noqa: E731  keep covariances SPD under perturbation
        q = LGSSMParams(A, B, C, sym(Q), sym(R), m0, sym(P0))
        alpha_full = torch.where(alpha > 0, al, alpha)
        f = kalman.filter(q, a, u, alpha_full, method=method)
        return (f.log_marginal, *kalman.smooth(q, f, u))

    roots = [torch.linalg.cholesky(x) for x in (p.Q, p.R, p.init_cov)]
    inputs = (p.A, p.B, p.C, roots[0], roots[1], p.init_mean, roots[2], a, u,
              torch.rand(4, dtype=F64) + 0.5)
    inputs = tuple(x.clone().requires_grad_() for x in inputs)
    assert torch.autograd.gradcheck(fn, inputs)


@pytest.mark.parametrize("T", [3, 5])
def test_gradcheck_parallel_odd_lengths(T):
    # the odd/even scan's backward through its odd-length branches
    p, a, u = system(T=T, Dz=2, Da=1, Du=1, seed=19)
    alpha = torch.rand(T, dtype=F64) + 0.5

    def fn(A, B, C, Q, m0, a, u, al):
        f = kalman.filter(LGSSMParams(A, B, C, Q @ Q.mT, p.R, m0, p.init_cov), a, u, al,
                          method="parallel")
        return f.log_marginal, f.means, f.covs, f.pred_means, f.pred_covs

    inputs = (p.A, p.B, p.C, torch.linalg.cholesky(p.Q), p.init_mean, a, u, alpha)
    assert torch.autograd.gradcheck(fn, tuple(x.clone().requires_grad_() for x in inputs))


def test_gradcheck_update_and_predict_steps():
    p, a, u = system((3,), Dz=2, Da=2, Du=1, seed=10)

    def fn(m, P, A, B, uu, Q, aa, C, R, al):
        m, P = kalman.predict_step(m, P @ P.mT, A, B, uu, Q @ Q.mT)
        return kalman.update_step(m, P, aa, C, R @ R.mT, al)

    inputs = (p.init_mean, torch.linalg.cholesky(p.init_cov), p.A[:, 0], p.B[:, 0], u[:, 0],
              torch.linalg.cholesky(p.Q), a[:, 0], p.C[:, 0], torch.linalg.cholesky(p.R[:, 0]),
              torch.tensor([0.7, 1.0, 3.0], dtype=F64))
    assert torch.autograd.gradcheck(fn, tuple(x.clone().requires_grad_() for x in inputs))


# ----------------------------------------------------------------------------- sampling, rollout


def test_posterior_samples_match_smoother():
    p, a, u = system((2,), T=5, Dz=2, Da=2, Du=1, seed=11)
    alpha = torch.tensor([[1.0, 0.0, 1.0, 0.5, 1.0]] * 2, dtype=F64)
    torch.manual_seed(0)
    n = 40000
    z = kalman.sample_posterior(p, a, u, alpha, sample_shape=(n,))
    assert z.shape == (n, 2, 5, 2)
    s = kalman.smooth(p, kalman.filter(p, a, u, alpha), u)
    var = s.covs.diagonal(dim1=-2, dim2=-1)
    # 5 standard errors: a bug shifts these by far more, chance alone essentially never
    assert ((z.mean(0) - s.means).abs() < 5 * (var / n).sqrt()).all()
    d = z - z.mean(0)
    cov = torch.einsum("n...i,n...j->...ij", d, d) / (n - 1)
    se = ((var.unsqueeze(-1) * var.unsqueeze(-2) + s.covs ** 2) / n).sqrt()
    assert ((cov - s.covs).abs() < 5 * se).all()


def test_posterior_samples_are_reparameterised():
    p, a, u = system((3,), seed=12)
    A = p.A.clone().requires_grad_()
    torch.manual_seed(1)
    z = kalman.sample_posterior(p._replace(A=A), a, u, sample_shape=(4, 2))
    assert z.shape == (4, 2, 3, 6, 3)
    z.square().sum().backward()
    assert torch.isfinite(A.grad).all() and A.grad.abs().sum() > 0


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("batch_shape", BATCH_SHAPES, ids=str)
def test_predict_rollout_matches_steps(batch_shape, method):
    p, _, u = system(batch_shape, T=5, seed=13)
    means, covs = kalman.predict(p, p.init_mean, p.init_cov, u)
    assert means.shape == (*batch_shape, 4, 3) and covs.shape == (*batch_shape, 4, 3, 3)
    m, P = p.init_mean, p.init_cov
    for k in range(4):
        m, P = kalman.predict_step(m, P, p.A[..., k, :, :], p.B[..., k, :, :], u[..., k, :], p.Q)
        torch.testing.assert_close(means[..., k, :], m)
        torch.testing.assert_close(covs[..., k, :, :], P)
    # open-loop prediction is the filter with every measurement absent
    f = kalman.filter(p, torch.zeros(*batch_shape, 5, 2, dtype=F64), u,
                      torch.zeros(*batch_shape, 5, dtype=F64), method=method)
    torch.testing.assert_close(f.pred_means[..., 1:, :], means)
    torch.testing.assert_close(f.pred_covs[..., 1:, :, :], covs)


# ----------------------------------------------------------------------------- shapes


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("batch_shape", BATCH_SHAPES, ids=str)
def test_constant_and_unbatched_params_broadcast(batch_shape, method):
    p, a, u = system(seed=14)  # unbatched
    const = p._replace(A=p.A[0], B=p.B[0], C=p.C[0], R=p.R[0])  # 2-D shorthand
    a_b = a.expand(*batch_shape, *a.shape) + torch.randn(*batch_shape, *a.shape, dtype=F64)
    u_b = u.expand(*batch_shape, *u.shape)
    f = kalman.filter(const, a_b, u_b, method=method)
    assert f.log_marginal.shape == batch_shape and f.covs.shape == (*batch_shape, 6, 3, 3)
    expanded = LGSSMParams(
        A=const.A.expand(*batch_shape, 5, 3, 3), B=const.B.expand(*batch_shape, 5, 3, 2),
        C=const.C.expand(*batch_shape, 6, 2, 3), Q=p.Q.expand(*batch_shape, 3, 3),
        R=const.R.expand(*batch_shape, 6, 2, 2), init_mean=p.init_mean.expand(*batch_shape, 3),
        init_cov=p.init_cov.expand(*batch_shape, 3, 3))
    for x, y in zip(f, kalman.filter(expanded, a_b, u_b, method=method)):
        torch.testing.assert_close(x, y, rtol=1e-12, atol=1e-12)
    s = kalman.smooth(const, f, u_b)
    assert s.means.shape == (*batch_shape, 6, 3) and s.covs.shape == (*batch_shape, 6, 3, 3)


@pytest.mark.parametrize("batch_shape", BATCH_SHAPES, ids=str)
def test_single_step_functions_shapes(batch_shape):
    p, a, u = system(batch_shape, seed=15)
    m, P = kalman.predict_step(p.init_mean, p.init_cov, p.A[..., 0, :, :], None, None, p.Q)
    assert m.shape == (*batch_shape, 3) and P.shape == (*batch_shape, 3, 3)
    alpha = torch.full(batch_shape, 0.5, dtype=F64)  # 0-d when unbatched
    m, P, ll = kalman.update_step(m, P, a[..., 0, :], p.C[..., 0, :, :], p.R[..., 0, :, :], alpha)
    assert m.shape == (*batch_shape, 3) and P.shape == (*batch_shape, 3, 3)
    assert ll.shape == batch_shape


def test_filter_is_built_from_the_steps():
    p, a, u = system((2,), seed=16)
    alpha = torch.tensor([[1.0, 0.0, 0.4, 1.0, 1.0, 1.0]] * 2, dtype=F64)
    f = kalman.filter(p, a, u, alpha)
    m, P, total = p.init_mean, p.init_cov, 0
    for k in range(6):
        if k:
            m, P = kalman.predict_step(m, P, p.A[:, k - 1], p.B[:, k - 1], u[:, k - 1], p.Q)
        m, P, ll = kalman.update_step(m, P, a[:, k], p.C[:, k], p.R[:, k], alpha[:, k])
        total = total + ll
        torch.testing.assert_close(f.means[:, k], m)
        torch.testing.assert_close(f.covs[:, k], P)
    torch.testing.assert_close(f.log_marginal, total)


@pytest.mark.parametrize("method", METHODS)
def test_float32_runs_in_float32(method):
    p, a, u = system((2,), dtype=torch.float32, seed=17)
    f = kalman.filter(p, a, u, method=method)
    assert all(x.dtype == torch.float32 for x in f)
    f64 = kalman.filter(LGSSMParams(*(x.double() for x in p)), a.double(), u.double())
    torch.testing.assert_close(f.log_marginal.double(), f64.log_marginal, rtol=1e-4, atol=1e-4)


# ----------------------------------------------------------------------------- bad input


def _cases():
    p, a, u = system((2,), seed=18)
    nan_a = a.clone()
    nan_a[0, 1, 0] = float("nan")
    notpd = p.R.clone()
    notpd[1, 2] = torch.tensor([[1.0, 2.0], [2.0, 1.0]], dtype=F64)
    return [
        (r"params\.A: got shape \(2, 5, 2, 3\), expected \(\*batch, 1 or 5, 3, 3\)",
         dict(A=p.A[..., :2, :])),
        (r"params\.C: got shape \(2, 4, 2, 3\).*time axis \(dim -3\) has length 4",
         dict(C=p.C[:, :4])),
        (r"params\.R: got shape \(2, 6, 3, 3\), expected \(\*batch, 1 or 6, 2, 2\)",
         dict(R=torch.eye(3, dtype=F64).expand(2, 6, 3, 3))),
        (r"params\.Q: got shape \(2, 2\), expected \(\*batch, 3, 3\)",
         dict(Q=torch.eye(2, dtype=F64))),
        (r"u: got shape \(2, 6, 2\), expected \(\*batch, 5, 2\)", dict(u=torch.zeros(2, 6, 2,
                                                                                  dtype=F64))),
        (r"a: got shape \(2, 6, 3\), expected \(\*batch, T, 2\)",
         dict(a=torch.zeros(2, 6, 3, dtype=F64))),
        (r"alpha: got shape \(2, 5\), expected \(\*batch, 6\)",
         dict(alpha=torch.ones(2, 5, dtype=F64))),
        (r"alpha: got negative values", dict(alpha=-torch.ones(2, 6, dtype=F64))),
        (r"a: got non-finite values", dict(a=nan_a)),
        (r"params\.R: .*not positive-definite", dict(R=notpd)),
        (r"params\.init_cov: got a non-symmetric", dict(init_cov=torch.tensor(
            [[1.0, 0.5, 0], [0, 1, 0], [0, 0, 1]], dtype=F64))),
        (r"u: got dtype torch\.float32, expected torch\.float64", dict(u=u.float())),
        (r"batch shapes do not broadcast", dict(a=torch.zeros(3, 6, 2, dtype=F64))),
        (r"u: got controls but params\.B is None", dict(B=None)),
    ]


@pytest.mark.parametrize("match,changes", _cases(), ids=lambda x: x if isinstance(x, str) else "")
def test_bad_input_raises_value_error_naming_argument(match, changes):
    p, a, u = system((2,), seed=18)
    args = dict(a=a, u=u, alpha=None)
    args.update({k: v for k, v in changes.items() if k in args})
    p = p._replace(**{k: v for k, v in changes.items() if k not in args})
    with pytest.raises(ValueError, match=match):
        kalman.filter(p, **args)


def test_bad_params_type_and_filtered_type():
    p, a, u = system()
    with pytest.raises(ValueError, match="params: expected an LGSSMParams"):
        kalman.filter(tuple(p), a, u)
    with pytest.raises(ValueError, match="filtered: expected the Filtered"):
        kalman.smooth(p, (1, 2), u)
    with pytest.raises(ValueError, match=r"params\.A: got shape \(5, 3, 3\), expected a time "
                       r"axis \(dim -3\) of length 1 or 3"):
        kalman.predict(p, p.init_mean, p.init_cov, u[:3])


# ----------------------------------------------------------------------------- the fused kernel


def test_fused_reads_strided_and_broadcast_inputs():
    """kernels.c indexes its inputs by batch and time strides: transposed, sliced and expanded
    views must give what the sequential path gives on contiguous copies."""
    p, a, u = system((4,), T=7, seed=50)
    alpha = torch.rand(4, 7, dtype=F64)
    alpha[:, 3] = 0.0
    big = torch.rand(7, 2 * 4, dtype=F64)
    big[:, ::2] = alpha.T
    views = LGSSMParams(
        A=p.A.mT.contiguous().mT,              # column-major matrices: copied by _strided
        B=p.B[:, :, :, :].clone()[..., :2],
        C=p.C[:1, :1].expand(4, 7, 2, 3),      # constant and shared: strides 0
        Q=p.Q, R=p.R[:, ::1],
        init_mean=torch.cat([p.init_mean, p.init_mean], -1)[..., ::2],  # strided vector
        init_cov=p.init_cov)
    a_view = torch.cat([a, a], -1)[..., ::2]    # strided measurements
    alpha_view = big[:, ::2].T                  # (4, 7) with strides (2, 8)
    assert not a_view.is_contiguous() and not alpha_view.is_contiguous()
    f = kalman.filter(views, a_view, u, alpha_view, method="fused")
    ref = kalman.filter(LGSSMParams(*(x.contiguous() for x in views)), a_view.contiguous(),
                        u, alpha_view.contiguous(), method="sequential")
    for x, y in zip(f, ref):
        torch.testing.assert_close(x, y, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("T", [1, 2, 9])
@pytest.mark.parametrize("controls", ["u", "B only", "none"])
def test_fused_matches_filterpy_without_controls_and_at_short_lengths(T, controls):
    p, a, u = system((3,), T=T, seed=51 + T)
    if controls == "B only":
        u = None
    elif controls == "none":
        p, u = p._replace(B=None), None
    f = kalman.filter(p, a, u, method="fused")
    for *q, a_i, u_i, ll, ms, Ps, pm, pP in flat_items((3,), *p, a, u, *f):
        ref = filterpy_run(LGSSMParams(*q), a_i, u_i)
        for ours, theirs in zip((ll, ms, Ps, pm, pP), ref[:5]):
            np.testing.assert_allclose(ours.numpy(), theirs, rtol=1e-8, atol=1e-10)


def test_fused_float32_accumulates_in_double():
    """The kernel computes in double whatever the storage type, so in float32 it is at least
    as close to the float64 filter as the torch path, at T = 256."""
    p, a, u = system((8,), T=256, seed=53)
    p = p._replace(A=p.A * 0.6)
    f64 = kalman.filter(p, a, u, method="sequential")
    p32, a32, u32 = LGSSMParams(*(x.float() for x in p)), a.float(), u.float()
    fused = kalman.filter(p32, a32, u32, method="fused")
    torch_path = kalman.filter(p32, a32, u32, method="sequential")
    assert all(x.dtype == torch.float32 for x in fused)
    err = {name: [(getattr(g, name).double() - getattr(f64, name)).abs().max().item()
                  for g in (fused, torch_path)] for name in ("log_marginal", "means", "covs")}
    for name, (e_fused, e_torch) in err.items():
        assert e_fused <= e_torch * 1.01 + 1e-7, err


def test_fused_reports_a_numerical_failure():
    # covariances that overflow double at the first prediction: the kernel stops there and
    # names the sequence and step
    p, a, u = system((2,), T=4, seed=54)
    p = p._replace(A=1e200 * torch.eye(3, dtype=F64).expand(2, 3, 3, 3))
    with pytest.raises(ValueError, match=r"fused: sequence 0 of the flattened batch, step 1\).*"
                                         r"lost positive-definiteness"):
        kalman.filter(p, a, u, method="fused")


def test_without_the_kernel_auto_falls_back():
    from lgssm_ppl import native

    p, a, u = system((2,), seed=55)
    with native.disabled():
        for x, y in zip(kalman.filter(p, a, u), kalman.filter(p, a, u, method="sequential")):
            assert torch.equal(x, y)
        with pytest.raises(ValueError, match=r"the C kernel is unavailable: turned off by"):
            kalman.filter(p, a, u, method="fused")


_BUILD = """
import os, sys
from lgssm_ppl import native
lib = native.library()
print(lib is not None, native.unavailable_reason())
print(sorted(os.listdir(os.environ["LGSSM_CACHE_DIR"])) if os.path.isdir(os.environ["LGSSM_CACHE_DIR"]) else [])
"""


def test_kernel_builds_into_the_cache_and_reports_a_broken_compiler(tmp_path):
    import subprocess
    import sys

    def run(**env):
        full = {**os.environ, "LGSSM_CACHE_DIR": str(tmp_path / "cache"), **env}
        out = subprocess.run([sys.executable, "-c", _BUILD], env=full, capture_output=True,
                             text=True, timeout=120)
        assert out.returncode == 0, out.stderr
        return out.stdout.splitlines()

    ok, files = run()
    assert ok.startswith("True None")
    built = [f for f in eval(files) if f.endswith(".so")]
    assert len(built) == 1 and built[0].startswith("kf-")
    assert run()[0].startswith("True")  # loads what is there
    off = run(LGSSM_NATIVE="0")
    assert off[0] == "False turned off by LGSSM_NATIVE=0"
    broken = run(CC="false", LGSSM_CACHE_DIR=str(tmp_path / "other"))
    assert broken[0].startswith("False could not build or load") and "failed" in broken[0]


def test_kernel_cache_refuses_a_shared_temp_folder(tmp_path):
    from lgssm_ppl import native

    private = tmp_path / "mine"
    native.check_private(private)
    assert (private.stat().st_mode & 0o777) == 0o700
    open_folder = tmp_path / "open"
    open_folder.mkdir()
    open_folder.chmod(0o777)
    with pytest.raises(OSError, match="not private to this user"):
        native.check_private(open_folder)


def test_degenerate_calls_are_clear_errors_or_work():
    """A zero horizon, a Filtered of another Dz are clear errors; an empty batch works."""
    def params(Dz):
        eye = torch.eye(Dz, dtype=F64)
        return LGSSMParams(A=eye, B=torch.ones(Dz, 1, dtype=F64), C=eye, Q=eye, R=eye,
                           init_mean=torch.zeros(Dz, dtype=F64), init_cov=eye)

    m, P = torch.zeros(3, 2, dtype=F64), torch.eye(2, dtype=F64).expand(3, 2, 2)
    with pytest.raises(ValueError, match="horizon H >= 1"):
        kalman.predict(params(2), m, P, torch.zeros(3, 0, 1, dtype=F64))
    means, covs = kalman.predict(params(2), m[:0], P[:0], torch.zeros(0, 2, 1, dtype=F64))
    assert means.shape == (0, 2, 2) and covs.shape == (0, 2, 2, 2)
    a, u = torch.randn(3, 5, 2, dtype=F64), torch.zeros(3, 4, 1, dtype=F64)
    f = kalman.filter(params(2), a, u)
    with pytest.raises(ValueError, match=r"state dimension Dz=2, but params.A is \(3, 3\)"):
        kalman.smooth(params(3), f)
    empty = kalman.smooth(params(2), kalman.filter(params(2), a[:0], u[:0]))
    assert empty.means.shape == (0, 5, 2)


@pytest.mark.parametrize("init_cov", [1e4, 20.0], ids=str)
def test_parallel_float32_random_walk_diffuse_prior_long_sequence(init_cov):
    """A random walk (A = I) from a diffuse prior over T = 1000 steps, the path
    method="auto" takes under autograd for long sequences: float32 within 1e-4 of float64
    (it erred 9.0 against means of up to 9.65 with init_cov = 1e4 I when the scan ran in
    float32)."""
    g = torch.Generator().manual_seed(5)
    Dz, T, B = 3, 1000, 4
    eye = torch.eye(Dz, dtype=F64)
    C = torch.randn(2, Dz, generator=g, dtype=F64)
    p = LGSSMParams(A=eye, B=None, C=C, Q=0.01 * eye, R=0.1 * torch.eye(2, dtype=F64),
                    init_mean=torch.zeros(Dz, dtype=F64), init_cov=init_cov * eye)
    z = torch.cumsum(0.1 * torch.randn(B, T, Dz, generator=g, dtype=F64), 1)
    a = z @ C.T + 0.3 * torch.randn(B, T, 2, generator=g, dtype=F64)
    ref = kalman.filter(p, a, method="sequential")
    p32 = LGSSMParams(*(None if x is None else x.float().requires_grad_() for x in p))
    assert kalman.torch_path("auto", B, T, Dz, grad=True) == "parallel"
    f = kalman.filter(p32, a.float(), method="auto")
    assert f.means.dtype == torch.float32 and f.means.requires_grad
    torch.testing.assert_close(f.means.double(), ref.means, rtol=0, atol=1e-4)
    torch.testing.assert_close(f.covs.double(), ref.covs, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(f.log_marginal.double(), ref.log_marginal, rtol=1e-6, atol=1e-3)
