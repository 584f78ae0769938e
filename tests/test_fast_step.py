"""The fast training step against its reference: Pyro's ``Trace_ELBO`` on the model's Pyro pair.

With the same seeded sample, on the CPU recipes' models with random and with trained weights,
:func:`lgssm_ppl.training.fast_step.direct_loss` gives the reference step's loss within 1e-5
relative and its gradient within 1e-5 relative (norm-wise) over the whole model and over each
network; each parameter tensor's gradient within 3e-5. The per-tensor slack is the float32
reference's own rounding in its smallest gradients (the GRU's learned initial input): against
the float64 filter the kernel's gradients are within 1e-6 where the float32 torch filter's are
up to 1e-5 off (``test_kernel_is_closer_to_float64_than_the_float32_reference``). In float64
the kernel's log-marginal and adjoint equal the torch filter's to rounding.
"""
import copy
from pathlib import Path

import pyro
import pyro.distributions as dist
import pytest
import torch
from pyro.infer import Trace_ELBO
from torch import nn

from lgssm_ppl.checkpoint import load_checkpoint
from lgssm_ppl.config import ModelConfig, load_recipe
from lgssm_ppl.distributions import CollapsedLGSSM
from lgssm_ppl.model import LatentDynamicsModel
from lgssm_ppl.native import gru_filter
from lgssm_ppl.plugins import GUIDES
from lgssm_ppl.training.fast_step import _gru_weights, direct_loss, fast_step_reason, kernel_reason
from lgssm_ppl.training.objective import ELBOLoss

PRETRAINED = Path(__file__).resolve().parents[1] / "recipes" / "pretrained"
TOL = 1e-5
TOL_TENSOR = 3e-5


def _model(recipe: str, weights: str) -> LatentDynamicsModel:
    # pyro.module copies a stored parameter of the same name into the module: a fresh store
    # keeps an earlier test's weights out of this model
    pyro.clear_param_store()
    if weights == "trained":
        model, _ = load_checkpoint(PRETRAINED / f"{recipe.split('_')[0]}.pt")
        model.train()
        return model
    torch.manual_seed(3)
    return LatentDynamicsModel(load_recipe(recipe).model)


def _batch(model, recipe: str, B: int = 3, seed: int = 0):
    T, c = load_recipe(recipe).data.window, model.config
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(B, T, c.channels, c.image_size, c.image_size, generator=g)
    u = torch.randn(B, T - 1, c.u_dim, generator=g)
    return x, u


def _loss_and_grads(model, fn, seed):
    model.zero_grad()
    torch.manual_seed(seed)
    loss = fn()
    loss.backward()
    return float(loss.detach()), {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}


def _compare(model, x, u, kl_scale=1.0, mask=None):
    ref = _loss_and_grads(model, lambda: Trace_ELBO().differentiable_loss(
        model.model, model.guide, x, u, mask=mask, kl_scale=kl_scale), seed=11)
    fast = _loss_and_grads(model, lambda: direct_loss(model, x, u, kl_scale, mask), seed=11)
    assert abs(fast[0] - ref[0]) <= TOL * abs(ref[0]), (fast[0], ref[0])
    assert fast[1].keys() == ref[1].keys()
    errors = {n: float((fast[1][n] - g).norm() / g.norm().clamp_min(1e-30)) for n, g in ref[1].items()}
    assert max(errors.values()) <= TOL_TENSOR, errors
    for prefix in ("", "encoder.", "decoder.", "dynamics."):
        names = [n for n in ref[1] if n.startswith(prefix)]
        if not names:  # a zero KL weight: no gradient reaches the dynamics
            continue
        want = torch.cat([ref[1][n].flatten() for n in names])
        got = torch.cat([fast[1][n].flatten() for n in names])
        assert float((got - want).norm() / want.norm()) <= TOL, (prefix, errors)


@pytest.mark.parametrize("recipe", ["pendulum_cpu", "ur10_cpu"])
@pytest.mark.parametrize("weights", ["random", "trained"])
def test_loss_and_gradients_equal_trace_elbo(recipe, weights):
    model = _model(recipe, weights)
    assert fast_step_reason(model) is None
    x, u = _batch(model, recipe)
    assert kernel_reason(model.dynamics, x[..., :1, 0, 0].expand(-1, -1, model.config.a_dim), u) is None
    _compare(model, x, u)


@pytest.mark.parametrize("recipe", ["pendulum_cpu", "ur10_cpu"])
def test_masked_frames_and_kl_scale_equal_trace_elbo(recipe):
    """Dropped frames (alpha = 0 in the filter, left out of q and p(x | a)) and the annealed
    KL weight, on trained weights; a zero KL weight drops the a-terms in both."""
    model = _model(recipe, "trained")
    x, u = _batch(model, recipe, seed=1)
    mask = torch.rand(x.shape[:2], generator=torch.Generator().manual_seed(2)) > 0.3
    mask[:, 0] = True
    _compare(model, x, u, kl_scale=0.3, mask=mask)
    _compare(model, x, u, kl_scale=0.0)


def test_kernel_equals_the_torch_filter_in_float64():
    """Log-marginal and gradients of a, u and every dynamics parameter (Q and R learned,
    fractional and zero alpha) against CollapsedLGSSM's torch filter, to rounding."""
    cfg = ModelConfig.from_dict({**load_recipe("pendulum_cpu").model.to_dict(),
                                 "learn_Q": True, "learn_R": True})
    torch.manual_seed(0)
    dyn = LatentDynamicsModel(cfg).double().dynamics
    with torch.no_grad():
        for p in dyn.parameters():
            p += 0.1 * torch.randn_like(p)
    a = torch.randn(5, 7, cfg.a_dim, dtype=torch.float64, requires_grad=True)
    u = torch.randn(5, 6, cfg.u_dim, dtype=torch.float64, requires_grad=True)
    alpha = torch.rand(5, 7, dtype=torch.float64) * (torch.rand(5, 7) > 0.2)
    params = [a, u, *dyn.parameters()]
    ref = CollapsedLGSSM(dyn, u, alpha).log_prob(a)
    g_ref = torch.autograd.grad((ref * torch.arange(1.0, 6.0, dtype=torch.float64)).sum(), params)
    fast = gru_filter.log_marginal(a, u, alpha, _gru_weights(dyn))
    g_fast = torch.autograd.grad((fast * torch.arange(1.0, 6.0, dtype=torch.float64)).sum(), params)
    torch.testing.assert_close(fast, ref, rtol=1e-10, atol=1e-10)
    for r, f in zip(g_ref, g_fast):
        torch.testing.assert_close(f, r, rtol=1e-9, atol=1e-10)


@pytest.mark.parametrize("recipe", ["pendulum_cpu", "ur10_cpu"])
def test_kernel_is_closer_to_float64_than_the_float32_reference(recipe):
    """The prior's gradient on trained weights: the kernel (double inside) within 1e-6 of the
    float64 torch filter for every dynamics parameter, the float32 reference within 2e-5."""
    model = _model(recipe, "trained")
    x, u = _batch(model, recipe)
    a = model.encoder(x)[0].detach()
    dyn = model.dynamics
    params = list(dyn.parameters())
    g_ref = torch.autograd.grad(CollapsedLGSSM(dyn, u).log_prob(a).sum(), params)
    g_fast = torch.autograd.grad(gru_filter.log_marginal(a, u, None, _gru_weights(dyn)).sum(), params)
    dyn64 = copy.deepcopy(dyn).double()
    g_true = torch.autograd.grad(CollapsedLGSSM(dyn64, u.double()).log_prob(a.double()).sum(),
                                 list(dyn64.parameters()))
    for r, f, t in zip(g_ref, g_fast, g_true):
        assert float((f.double() - t).norm() / t.norm()) <= 1e-6
        assert float((r.double() - t).norm() / t.norm()) <= 2e-5


class _UnreparameterizedNormal(dist.Normal):
    has_rsample = False


@GUIDES.register("test_score_guide")
class _ScoreGuide(nn.Module):
    """A guide without rsample: Trace_ELBO adds its score-function term, which the direct
    loss does not compute."""

    def __init__(self, config):
        super().__init__()

    def forward(self, mean, scale):
        return _UnreparameterizedNormal(mean, scale).to_event(1)


def test_uncovered_plugin_runs_the_reference_with_its_reason():
    cfg = ModelConfig.from_dict({**load_recipe("pendulum_cpu").model.to_dict(),
                                 "guide": "test_score_guide"})
    torch.manual_seed(0)
    model = LatentDynamicsModel(cfg)
    loss = ELBOLoss(model, fast=True)
    assert "guide plugin 'test_score_guide'" in loss.reason
    x, u = _batch(model, "pendulum_cpu", B=2)
    torch.manual_seed(5)
    got = loss(x, u)
    torch.manual_seed(5)
    want = Trace_ELBO().differentiable_loss(model.model, model.guide, x, u)
    assert float(got) == float(want)
    pyro.clear_param_store()


def test_train_config_switch():
    model = _model("pendulum_cpu", "random")
    assert load_recipe("pendulum_cpu").train.fast_step is True
    assert ELBOLoss(model, fast=True).reason is None
    assert ELBOLoss(model, fast=False).reason == "train.fast_step=false"
    assert load_recipe("pendulum_cpu", ["train.fast_step=false"]).train.fast_step is False
    with pytest.raises(ValueError, match="train.fast_step"):
        load_recipe("pendulum_cpu", ["train.fast_step=sometimes"])
