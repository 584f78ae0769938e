"""The Pyro model/guide pair: ELBO machinery, the analytic linear-Gaussian toy, learning."""
import math

import pyro
import pyro.optim
import pytest
import torch
from pyro import poutine
from pyro.infer import SVI, Trace_ELBO
from torch import nn

from lgssm_ppl.distributions import CollapsedLGSSM
from lgssm_ppl.config import ModelConfig
from lgssm_ppl.model import DeltaGuide, DiagNormalGuide, LatentDynamicsModel
from lgssm_ppl.plugins import GUIDES, UnknownPluginError
from test_distributions import dense_gaussian

SMALL = dict(image_size=8, encoder="mlp", decoder="mlp", z_dim=2, a_dim=2, u_dim=1,
             num_bases=3, rnn_hidden=8)


def small_model(**overrides):
    torch.manual_seed(0)
    pyro.clear_param_store()
    return LatentDynamicsModel(ModelConfig(**{**SMALL, **overrides}))


def batch(B=3, T=5, size=8):
    torch.manual_seed(1)
    return torch.rand(B, T, 1, size, size), torch.randn(B, T - 1, 1)


# ----------------------------------------------------------------------------- config


def test_config_round_trip_and_errors():
    cfg = ModelConfig(z_dim=10, a_dim=4, u_dim=2, encoder_channels=(8, 16))
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    d = cfg.to_dict()
    d["encoder_channels"] = [8, 16]  # as read back from JSON
    assert ModelConfig.from_dict(d) == cfg
    with pytest.raises(ValueError, match="unknown key.*zdim"):
        ModelConfig.from_dict({"zdim": 3})
    with pytest.raises(ValueError, match="ModelConfig.z_dim.*expected a int"):
        ModelConfig.from_dict({"z_dim": "3"})


def test_default_model_is_the_paper_pendulum():
    m = LatentDynamicsModel()
    assert m.config.num_bases == 15 and m.dynamics.gru.hidden_size == 128
    # encoder + decoder 4.25 M, dynamics 55 k (the released code's extra R head, 2.1 M,
    # is not part of the paper's model)
    assert sum(p.numel() for p in m.parameters()) == 4306662


# ----------------------------------------------------------------------------- ELBO machinery


def test_svi_step_runs_and_changes_parameters():
    m = small_model()
    x, u = batch()
    svi = SVI(m.model, m.guide, pyro.optim.Adam({"lr": 1e-2}), Trace_ELBO())
    before = {k: v.detach().clone() for k, v in m.state_dict().items()}
    losses = [svi.step(x, u) for _ in range(3)]
    assert all(math.isfinite(v) for v in losses)
    names = set(pyro.get_param_store().keys())
    assert "lgssm$$$dynamics.gru.weight_hh_l0" in names and "lgssm$$$encoder.net.1.weight" in names
    changed = [k for k, v in m.state_dict().items() if not torch.equal(v, before[k])]
    assert any(k.startswith("dynamics.") for k in changed)
    assert any(k.startswith("encoder.") for k in changed)


def test_elbo_module_with_torch_optimiser():
    m = small_model()
    x, u = batch()
    elbo = Trace_ELBO()(m.model, m.guide)
    assert isinstance(elbo, nn.Module)
    opt = torch.optim.Adam(m.parameters(), lr=1e-2)
    w = m.dynamics.C_bases.detach().clone()
    for _ in range(3):
        opt.zero_grad()
        loss = elbo(x, u)  # the negative ELBO, differentiable
        loss.backward()
        opt.step()
    assert torch.isfinite(loss) and not torch.equal(w, m.dynamics.C_bases)


def test_loss_terms_match_trace_elbo_with_all_weights():
    """With the same random numbers Trace_ELBO's loss is -B * loss_terms' weighted elbo, for
    recon_weight, kl_weight and kl_scale all different from 1, and for kl_scale = 0."""
    m = small_model(recon_weight=0.95, kl_weight=0.8)
    x, u = batch()
    for kl_scale in (0.3, 0.0):
        pyro.set_rng_seed(5)
        loss = Trace_ELBO().differentiable_loss(m.model, m.guide, x, u, kl_scale=kl_scale)
        pyro.set_rng_seed(5)
        t = m.loss_terms(x, u, kl_scale=kl_scale)
        torch.testing.assert_close(loss, -3 * t["elbo"])
        torch.testing.assert_close(t["kl"], -(t["log_prior"] + t["entropy"]))
        expected = 0.95 * t["recon"] - kl_scale * 0.8 * t["kl"]
        torch.testing.assert_close(t["elbo"], expected)


@pytest.mark.parametrize("name", ["gru_filtered", "gru_measurement", "constant"])
def test_vectorized_particles_broadcast(name):
    """Particles as an extra batch dim left of the plate: with a deterministic (delta) guide
    every particle gives the same bound, so the vectorised mean equals one particle."""
    m = small_model(guide="delta", dynamics=name)
    x, u = batch()
    one = Trace_ELBO().loss(m.model, m.guide, x, u)
    many = Trace_ELBO(num_particles=4, vectorize_particles=True, max_plate_nesting=1).loss(
        m.model, m.guide, x, u)
    assert many == pytest.approx(one, rel=1e-5)


def test_mask_removes_frames_from_the_bound():
    """A masked frame's pixels change nothing: not reconstructed, not a measurement (alpha 0),
    not in q; and masking equals alpha = 0 for the prior."""
    m = small_model()
    x, u = batch(B=2, T=6)
    mask = torch.ones(2, 6, dtype=torch.bool)
    mask[:, 3] = False
    other = x.clone()
    other[:, 3] = torch.rand_like(other[:, 3])
    losses = []
    for xx in (x, other):
        pyro.set_rng_seed(3)
        losses.append(Trace_ELBO().loss(m.model, m.guide, xx, u, mask=mask))
    assert losses[0] == pytest.approx(losses[1], rel=1e-6)
    pyro.set_rng_seed(3)
    unmasked = Trace_ELBO().loss(m.model, m.guide, other, u)
    assert abs(unmasked - losses[1]) > 1e-3
    with pytest.raises(ValueError, match="bool tensor"):
        m.model(x, u, mask=mask.float())


def test_guides_swap_by_name():
    assert GUIDES.get("diag_normal") is DiagNormalGuide and GUIDES.get("delta") is DeltaGuide
    m = small_model(guide="delta")
    x, u = batch()
    t = m.loss_terms(x, u)
    assert t["entropy"] == 0
    mean, _ = m.encode(x)
    tr = poutine.trace(m.guide).get_trace(x, u)
    torch.testing.assert_close(tr.nodes["a"]["value"], mean)
    with pytest.raises(UnknownPluginError, match="delta, diag_normal"):
        small_model(guide="flow")


@pytest.mark.parametrize("name", ["gru_filtered", "gru_measurement", "constant"])
def test_dynamics_swap_by_name(name):
    m = small_model(dynamics=name)
    x, u = batch()
    assert math.isfinite(Trace_ELBO().loss(m.model, m.guide, x, u))


def test_bad_inputs_are_value_errors():
    m = small_model()
    x, u = batch()
    with pytest.raises(ValueError, match=r"u: got \(3, 5, 1\), expected \(3, 4, 1\)"):
        m.model(x, torch.zeros(3, 5, 1))
    with pytest.raises(ValueError, match="non-finite"):
        m.guide(torch.full_like(x, float("nan")), u)
    with pytest.raises(ValueError, match="alpha"):
        m.model(x, u, alpha=torch.ones(3, 4))
    with pytest.raises(ValueError, match="one batch dim"):
        m.model(x[None], u[None])


def test_filter_predict_linearize_and_alpha():
    m = small_model()
    x, u = batch(B=3, T=5)
    a = m.encode(x)[0]
    post = m.filter(a, u)
    pred = m.predict(post, torch.zeros(3, 4, 1))
    assert pred.z_means.shape == (3, 4, 2) and pred.images.shape == (3, 4, 1, 8, 8)
    # linearize propagates no covariance, and gives the very matrices predict() used
    u_plan = torch.randn(3, 4, 1)
    A, B = m.linearize(post.means[:, -1], post.state, u_plan)
    pred = m.predict(post, u_plan)
    assert torch.equal(A, pred.A) and torch.equal(B, pred.B)
    L = m.reconstruction_error(x)
    assert L.shape == (3, 5)
    torch.testing.assert_close(m.alpha(x, L.mean().item()), torch.log1p(L.mean() / L))


# ----------------------------------------------------------------------------- analytic toy


class IdentityEncoder(nn.Module):
    """q(a_k | x_k) = N(x_k flattened, sigma^2 I)."""

    def __init__(self, sigma):
        super().__init__()
        self.sigma = sigma

    def forward(self, x):
        mean = x.flatten(-3)
        return mean, torch.full_like(mean, self.sigma)


class LinearDecoder(nn.Module):
    def __init__(self, W, b):
        super().__init__()
        self.W, self.b = nn.Parameter(W), nn.Parameter(b)

    def forward(self, a):
        return (a @ self.W.T + self.b).unflatten(-1, (1, 2, 2))


def test_linear_gaussian_toy_elbo_is_analytic():
    """Identity encoder, constant LGSSM, linear-Gaussian decoder: log p(a | u) is the dense
    joint Gaussian, and the one-sample ELBO averages to its closed form
    E_q log N(x; W a + b, s^2) + E_q log N(a; m, S) + H[q]."""
    torch.manual_seed(0)
    T, Da, Dz, s, sigma, n = 4, 4, 2, 0.5, 0.3, 4000
    W, b = torch.randn(4, Da, dtype=torch.float64), torch.randn(4, dtype=torch.float64)
    cfg = ModelConfig(image_size=2, channels=1, a_dim=Da, z_dim=Dz, u_dim=1, dynamics="constant",
                      likelihood_scale=s, Q_init=0.2, R_init=0.4, init_cov=1.5)
    pyro.clear_param_store()
    m = LatentDynamicsModel(cfg, encoder=IdentityEncoder(sigma),
                            decoder=LinearDecoder(W, b)).double()
    dyn = m.dynamics
    with torch.no_grad():
        dyn.A_bases.copy_(torch.tensor([[[0.9, 0.3], [-0.3, 0.9]]]))
        dyn.B_bases.copy_(torch.tensor([[[0.0], [0.5]]]))
        dyn.C_bases.copy_(torch.randn(1, Da, Dz))
    x1 = torch.rand(T, 1, 2, 2, dtype=torch.float64)
    u1 = torch.randn(T - 1, 1, dtype=torch.float64)
    A, B, C = (M.detach()[0] for M in (dyn.A_bases, dyn.B_bases, dyn.C_bases))
    mean_a, S = dense_gaussian(A.expand(T - 1, Dz, Dz), B.expand(T - 1, Dz, 1),
                               C.expand(T, Da, Dz), dyn.Q, dyn.R, dyn.init_mean, dyn.init_cov, u1)
    prior = torch.distributions.MultivariateNormal(mean_a, S)
    # log p(a | u) of the model equals the dense value
    a_test = torch.randn(3, T, Da, dtype=torch.float64)
    torch.testing.assert_close(CollapsedLGSSM(dyn, u1.expand(3, T - 1, 1)).log_prob(a_test),
                               prior.log_prob(a_test.flatten(-2)))
    # closed-form ELBO
    mu = x1.flatten(-3)  # (T, Da)
    resid = x1.flatten(-3) - mu @ W.T - b
    e_recon = (-0.5 / s ** 2 * (resid.square().sum(-1) + sigma ** 2 * W.square().sum())
               - 4 * math.log(s) - 2 * math.log(2 * math.pi)).sum()
    d = mu.flatten() - mean_a
    Si = torch.linalg.inv(S)
    e_prior = -0.5 * (d @ Si @ d + sigma ** 2 * Si.trace() + torch.logdet(2 * math.pi * S))
    entropy = T * Da * 0.5 * math.log(2 * math.pi * math.e * sigma ** 2)
    analytic = (e_recon + e_prior + entropy).item()
    # n copies of the sequence in the plate: per-sequence one-sample ELBOs
    x, u = x1.expand(n, *x1.shape), u1.expand(n, *u1.shape)
    pyro.set_rng_seed(0)
    guide_tr = poutine.trace(m.guide).get_trace(x, u)
    model_tr = poutine.trace(poutine.replay(m.model, trace=guide_tr)).get_trace(x, u)
    model_tr.compute_log_prob()
    guide_tr.compute_log_prob()
    per_seq = (model_tr.nodes["x"]["log_prob"] + model_tr.nodes["a"]["log_prob"]
               - guide_tr.nodes["a"]["log_prob"]).detach()
    se = per_seq.std().item() / math.sqrt(n)
    assert abs(per_seq.mean().item() - analytic) < 4 * se
    # Trace_ELBO over the same program is the sum of these terms
    pyro.set_rng_seed(0)
    loss = Trace_ELBO().loss(m.model, m.guide, x, u)
    assert loss == pytest.approx(-per_seq.sum().item(), rel=1e-9)


# ----------------------------------------------------------------------------- learning


def _linear_system_data(n, T, seed):
    """z_{k+1} = 0.97 R(0.3) z_k + [0, 0.4] u_k + N(0, 0.02^2), imaged as an 8x8 Gaussian
    blob centred at 3.5 + 1.6 z (x, y in px); u ~ N(0, 1)."""
    g = torch.Generator().manual_seed(seed)
    c, s = math.cos(0.3), math.sin(0.3)
    A = 0.97 * torch.tensor([[c, -s], [s, c]])
    Bm = torch.tensor([0.0, 0.4])
    u = torch.randn(n, T - 1, 1, generator=g)
    z = [torch.randn(n, 2, generator=g)]
    for k in range(T - 1):
        z.append(z[-1] @ A.T + u[:, k] * Bm + 0.02 * torch.randn(n, 2, generator=g))
    z = torch.stack(z, 1)
    grid = torch.arange(8.0)
    px = 3.5 + 1.6 * z
    gx = torch.exp(-0.5 * ((grid - px[..., :1]) / 1.2) ** 2)  # (n, T, 8)
    gy = torch.exp(-0.5 * ((grid - px[..., 1:]) / 1.2) ** 2)
    return (gy[..., :, None] * gx[..., None, :]).unsqueeze(-3), u


@pytest.fixture
def one_thread():
    """Tiny tensors: extra threads only add contention on shared CPUs."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.mark.slow
@pytest.mark.usefixtures("one_thread")
def test_svi_learns_dynamics_that_predict_ten_steps_ahead():
    """SVI on a known 2-D linear system (rotation by 0.3 rad/step): filtering 10 frames and
    predicting 10 more with the true controls must reconstruct frame 20 with less than half
    the squared error of the same trained encoder/decoder with untrained dynamics (A = I,
    which can only hold the blob where it was; after 3 rad of rotation that error is about
    that of a random frame) and less than half that of predicting the mean image."""
    torch.manual_seed(0)
    pyro.clear_param_store()
    cfg = ModelConfig(**{**SMALL, "num_bases": 3, "rnn_hidden": 16}, likelihood_scale=0.1,
                      Q_init=0.01, R_init=0.05, init_cov=1.0)
    m = LatentDynamicsModel(cfg)
    x, u = _linear_system_data(256, 12, seed=0)
    # 300 steps: the error at frame 20 is ~0.45 there (untrained 5.7, mean image 2.7)
    svi = SVI(m.model, m.guide, pyro.optim.ClippedAdam({"lr": 1e-2, "clip_norm": 10.0}),
              Trace_ELBO())
    g = torch.Generator().manual_seed(1)
    for step in range(300):
        idx = torch.randint(0, 256, (32,), generator=g)
        svi.step(x[idx], u[idx])
    xt, ut = _linear_system_data(128, 20, seed=7)
    untrained = LatentDynamicsModel(cfg)
    untrained.encoder, untrained.decoder = m.encoder, m.decoder

    def error(model):
        with torch.no_grad():
            post = model.filter(model.encode(xt[:, :10])[0], ut[:, :9])
            pred = model.predict(post, ut[:, 9:])
            return (pred.images[:, -1] - xt[:, -1]).square().sum((-3, -2, -1)).mean().item()

    trained_err, untrained_err = error(m), error(untrained)
    mean_err = (xt[:, -1] - x.mean((0, 1))).square().sum((-3, -2, -1)).mean().item()
    assert trained_err < 0.5 * untrained_err, (trained_err, untrained_err, mean_err)
    assert trained_err < 0.5 * mean_err, (trained_err, untrained_err, mean_err)


def test_degenerate_calls_name_the_fix():
    """An empty batch, images of another dtype, NaN controls and a zero horizon are one
    clear ValueError each, not an error from deep inside torch."""
    m = small_model()
    x, u = batch()
    with pytest.raises(ValueError, match=r"empty batch .* at least one sequence"):
        m.loss_terms(x[:0], u[:0])
    with pytest.raises(ValueError, match=r"torch.float64 images, expected torch.float32 .* x.to"):
        m.loss_terms(x.double(), u.double())
    with pytest.raises(ValueError, match=r"torch.float64 images"):
        m.reconstruction_error(x.double())
    u_nan = u.clone()
    u_nan[0, 1] = float("nan")
    with pytest.raises(ValueError, match=r"u: got 1 non-finite control value\(s\)"):
        m.loss_terms(x, u_nan)
    post = m.filter(m.encode(x)[0], u)
    with pytest.raises(ValueError, match="horizon H >= 1"):
        m.predict(post, torch.zeros(3, 0, 1))


def test_weights_name_their_key():
    with pytest.raises(ValueError, match="model.recon_weight must be finite and > 0"):
        small_model(recon_weight=-1.0)
    from lgssm_ppl.model import _site_scale

    with pytest.raises(ValueError, match="model.recon_weight: got nan"):
        _site_scale(float("nan"), "model.recon_weight")
