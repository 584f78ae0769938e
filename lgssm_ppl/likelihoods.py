"""Image likelihoods ``p_theta(x_k | a_k)`` (eq. 6): LIKELIHOODS plugins.

A likelihood plugin is an ``nn.Module`` built as ``cls(config)`` from a
:class:`~lgssm_ppl.config.ModelConfig`; called on the decoder's mean image
``x_mean (*batch, T, C, H, W)`` in [0, 1] it returns a Pyro distribution with batch shape
``(*batch, T)`` and event shape ``(C, H, W)`` (``.to_event(3)``), so the model can mask frames
and then sum over time.

- ``gaussian``: ``N(x_mean, s^2)`` per pixel, ``s`` fixed (``likelihood_scale``) or learned
  (``learn_likelihood_scale``). With ``s^2 = 1/2`` its log density is minus the summed squared
  error, the released code's reconstruction loss, up to a constant.
- ``laplace``: ``Laplace(x_mean, s)`` per pixel, same scale options.
- ``bernoulli``: ``Bernoulli(x_mean)`` per pixel evaluated on grey values in [0, 1] (the
  binary cross-entropy of KVAE and the paper's "Bernoulli" option; not normalised for
  non-binary pixels).
"""
from __future__ import annotations

import math

import pyro.distributions as dist
import torch
from torch import Tensor, nn

from lgssm_ppl.plugins import LIKELIHOODS

__all__ = ["GaussianLikelihood", "LaplaceLikelihood", "BernoulliLikelihood"]

# clamp for Bernoulli probabilities so log p stays finite at saturated pixels
_EPS = 1e-6


class _ScaledLikelihood(nn.Module):
    """Shared scale handling: ``log_scale`` a parameter when learned, a buffer otherwise."""

    family = dist.Normal

    def __init__(self, config):
        super().__init__()
        if not config.likelihood_scale > 0:
            raise ValueError(f"likelihood_scale: got {config.likelihood_scale}, expected a "
                             "positive pixel noise scale")
        log_scale = torch.tensor(math.log(config.likelihood_scale))
        if config.learn_likelihood_scale:
            self.log_scale = nn.Parameter(log_scale)
        else:
            self.register_buffer("log_scale", log_scale)

    @property
    def scale(self) -> Tensor:
        return self.log_scale.exp()

    def forward(self, x_mean: Tensor) -> dist.TorchDistribution:
        return self.family(x_mean, self.scale.expand_as(x_mean)).to_event(3)


@LIKELIHOODS.register("gaussian")
class GaussianLikelihood(_ScaledLikelihood):
    """``x_k ~ N(x_mean_k, s^2 I)``."""

    family = dist.Normal


@LIKELIHOODS.register("laplace")
class LaplaceLikelihood(_ScaledLikelihood):
    """``x_k ~ Laplace(x_mean_k, s)`` per pixel."""

    family = dist.Laplace


@LIKELIHOODS.register("bernoulli")
class BernoulliLikelihood(nn.Module):
    """``x_k ~ Bernoulli(x_mean_k)`` per pixel, on grey values in [0, 1]."""

    def __init__(self, config):
        super().__init__()

    def forward(self, x_mean: Tensor) -> dist.TorchDistribution:
        # validate_args=False: grey values in (0, 1) are outside Bernoulli's support
        return dist.Bernoulli(probs=x_mean.clamp(_EPS, 1 - _EPS),
                              validate_args=False).to_event(3)
