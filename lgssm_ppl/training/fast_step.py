"""The training step's negative ELBO computed directly: the loss and gradients of Pyro's
``Trace_ELBO`` on :meth:`~lgssm_ppl.model.LatentDynamicsModel.model` /
:meth:`~lgssm_ppl.model.LatentDynamicsModel.guide`, without Pyro's traces in the hot path.

The Pyro pair stays the definition. For the reparameterised guides (``diag_normal``,
``delta``) ``Trace_ELBO``'s differentiable loss is the one-sample

    -( recon_weight * log p(x | a) + s * (log p(a | u) - log q(a | x)) ),   a ~ q(a | x)

summed over the batch, ``s = kl_scale * kl_weight`` (0 drops both ``a`` terms), masked frames
left out of ``q`` and ``p(x | a)`` and filtered with ``alpha = 0``. :func:`direct_loss` builds
the same distributions the guide and model build, draws ``a`` with the same ``rsample`` call
(so a seeded step draws the same sample) and sums the same log densities. ``log p(a | u)`` of
the ``gru_filtered`` dynamics comes from one C kernel call forward and one backward with an
analytic adjoint (:mod:`lgssm_ppl.native.gru_filter`); other dynamics use the torch filter.
The Bernoulli likelihood's density is written out (:func:`_recon_log_prob`).
Measurements: docs/design/fast-training-step.md.
"""
from __future__ import annotations

import math
from typing import Optional

import torch
from torch import Tensor, nn

__all__ = ["fast_step_reason", "kernel_reason", "direct_loss", "prior_log_prob"]


def _covered():
    from lgssm_ppl.dynamics import ConstantDynamics, GRUFilteredDynamics, GRUMeasurementDynamics
    from lgssm_ppl.likelihoods import BernoulliLikelihood, GaussianLikelihood, LaplaceLikelihood
    from lgssm_ppl.model import DeltaGuide, DiagNormalGuide

    return {"dynamics": (GRUFilteredDynamics, GRUMeasurementDynamics, ConstantDynamics),
            "guide": (DiagNormalGuide, DeltaGuide),
            "likelihood": (GaussianLikelihood, LaplaceLikelihood, BernoulliLikelihood)}


def fast_step_reason(model: nn.Module) -> Optional[str]:
    """Why :func:`direct_loss` does not stand for ``Trace_ELBO`` on this model, or None where it
    does: each plugin must be one whose sites it reproduces (a plugin of one's own may draw
    non-reparameterised samples, which ``Trace_ELBO`` scores differently)."""
    covered = _covered()
    config = model.config
    for family, module in (("dynamics", model.dynamics), ("guide", model.q),
                           ("likelihood", model.likelihood)):
        if type(module) not in covered[family]:
            name = getattr(config, family)
            return (f"the {family} plugin {name!r} ({type(module).__name__}) is not one the fast "
                    f"step covers ({', '.join(c.__name__ for c in covered[family])})")
    return None


def _gru_weights(dynamics) -> list[Tensor]:
    g = dynamics.gru
    return [g.weight_ih_l0, g.bias_ih_l0, g.weight_hh_l0, g.bias_hh_l0, dynamics.to_logits.weight,
            dynamics.to_logits.bias, dynamics.init_input, dynamics.A_bases, dynamics.B_bases,
            dynamics.C_bases, dynamics.Q, dynamics.R, dynamics.init_mean, dynamics.init_cov]


def kernel_reason(dynamics, a: Tensor, u: Tensor) -> Optional[str]:
    """Why ``log p(a | u)`` cannot come from the C kernel, or None where it can."""
    from lgssm_ppl.dynamics import GRUFilteredDynamics
    from lgssm_ppl.native import gru_filter

    if type(dynamics) is not GRUFilteredDynamics:
        return f"the kernel runs the gru_filtered dynamics, not {type(dynamics).__name__}"
    if a.dim() != 3:
        return f"the kernel takes one batch dimension, got a of shape {tuple(a.shape)}"
    return gru_filter.unusable([a, u, *dynamics.parameters()])


def prior_log_prob(dynamics, a: Tensor, u: Tensor, alpha: Optional[Tensor]) -> Tensor:
    """``log p(a | u)`` per sequence, as :class:`~lgssm_ppl.distributions.CollapsedLGSSM`'s
    ``log_prob``: from the C kernel where :func:`kernel_reason` allows, else (and where the
    kernel's double-precision factorisation fails) the torch filter with its safeguards."""
    from lgssm_ppl.distributions import CollapsedLGSSM
    from lgssm_ppl.kalman_ops import NotPDError
    from lgssm_ppl.native import gru_filter

    if kernel_reason(dynamics, a, u) is None:
        try:
            return gru_filter.log_marginal(a, u, alpha, _gru_weights(dynamics))
        except NotPDError:
            pass
    return CollapsedLGSSM(dynamics, u, alpha).log_prob(a)


def _recon_log_prob(likelihood, x_mean: Tensor, x: Tensor, mask: Optional[Tensor]) -> Tensor:
    """``sum log p(x | a)`` over the observed frames. The Bernoulli plugin's density is written
    out, ``x log p + (1 - x) log(1 - p)`` with ``p`` clamped as the plugin clamps it: the value
    of its ``Bernoulli(probs=p).log_prob`` (which goes through logits and back) in half the
    elementwise passes over the frames, which dominate the step after the filter."""
    from lgssm_ppl.likelihoods import _EPS, BernoulliLikelihood

    if type(likelihood) is BernoulliLikelihood:
        p = x_mean.clamp(_EPS, 1 - _EPS)
        log_q = torch.log1p(-p)
        frames = (x * (p.log() - log_q) + log_q).sum((-3, -2, -1))
        return (frames if mask is None else torch.where(mask, frames, 0.0)).sum()
    px = likelihood(x_mean)
    if mask is not None:
        px = px.mask(mask)
    return px.to_event(1).log_prob(x).sum()


def direct_loss(model: nn.Module, x: Tensor, u: Tensor, kl_scale: float = 1.0,
                mask: Optional[Tensor] = None) -> Tensor:
    """``Trace_ELBO().differentiable_loss(model.model, model.guide, x, u, mask=mask,
    kl_scale=kl_scale)`` computed directly (module docstring); a scalar."""
    weights, mask = model._inputs(x, u, None, mask)
    c = model.config
    scale = kl_scale * c.kl_weight
    if not (scale >= 0 and math.isfinite(scale)):
        raise ValueError(f"kl_scale * model.kl_weight: got {scale}, expected a finite weight >= 0")
    q = model.q(*model.encoder(x))
    if mask is not None:
        q = q.mask(mask)
    q = q.to_event(1)
    a = q.rsample()
    elbo = c.recon_weight * _recon_log_prob(model.likelihood, model.decode(a), x, mask)
    if scale > 0:
        log_prior = prior_log_prob(model.dynamics, a, u, weights)
        elbo = elbo + scale * (log_prior.sum() - q.log_prob(a).sum())
    return -elbo
