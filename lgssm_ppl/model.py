"""The paper's generative model and guide as a Pyro pair (section III-A, eqs. 5-9, 11-13).

Generative program of :meth:`LatentDynamicsModel.model` for a batch of B sequences::

    for b in plate("sequences", B):
        a_b ~ CollapsedLGSSM(dynamics, u_b, alpha_b)          # p(a | u), z marginalised (eq. 9)
        x_b ~ prod_k likelihood(decoder(a_b,k))                  # p(x | a) (eq. 6), observed

and of :meth:`LatentDynamicsModel.guide`::

    for b in plate("sequences", B):
        a_b ~ prod_k q(a_b,k | encoder(x_b,k))                   # q(a | x) (eq. 5)

so ``Trace_ELBO`` over the pair is eq. 8 with the KL estimated from one sample of ``a`` against
the exact Kalman marginal. Site ``"a"`` is scaled by ``kl_scale * kl_weight`` in both (KL / beta
annealing), site ``"x"`` by ``recon_weight``. A frame with ``mask = False`` is neither
reconstructed nor used as a measurement (``alpha = 0``), and its ``q(a_k)`` is left out too, so
the bound is that of the observed frames.

Shapes: ``x (B, T, C, H, W)`` float in [0, 1], ``u (B, T-1, Du)``, ``alpha, mask (B, T)``.
"""
from __future__ import annotations

import contextlib
import math
import warnings
from typing import NamedTuple, Optional

import pyro
import pyro.distributions as dist
import torch
from pyro import poutine
from torch import Tensor, nn

from lgssm_ppl.config import ModelConfig
from lgssm_ppl.distributions import CollapsedLGSSM
from lgssm_ppl.dynamics import DynamicsState, LinearGaussianDynamics, rollout
from lgssm_ppl.filtering import SequentialFiltered, filter_relinearized, filter_sequential
from lgssm_ppl.kalman_ops import NumericalError
from lgssm_ppl.networks import build_decoder, build_encoder, check_images
from lgssm_ppl.novelty import FrameStatistics, Novelty, NoveltyCalibration, as_novelty
from lgssm_ppl.plugins import DYNAMICS, GUIDES, LIKELIHOODS, NOVELTY

__all__ = ["LatentDynamicsModel", "Posterior", "Prediction", "DiagNormalGuide", "DeltaGuide"]

Posterior = SequentialFiltered
"""The filtered posterior :meth:`LatentDynamicsModel.filter` returns."""


def _warn_if_diverged(covs: Tensor) -> None:
    """A ``RuntimeWarning`` naming the first step whose predicted covariance ``covs (*b, H,
    Dz, Dz)`` is not finite (NaN or inf): it grew past the float range, e.g. from a posterior
    whose every frame was rejected, under dynamics that expand it."""
    if not covs.numel():
        return
    finite = torch.isfinite(covs).flatten(-2).all(-1).reshape(-1, covs.shape[-3]).all(0)
    if not bool(finite.all()):
        h = int((~finite).nonzero()[0])
        warnings.warn(f"predict: the predicted covariance stops being finite (NaN or inf) at step "
                      f"{h + 1} of {covs.shape[-3]}: the uncertainty outgrew {covs.dtype}'s range "
                      "(a posterior with every frame rejected, under expanding dynamics?); "
                      "predict a shorter horizon or filter more frames first", RuntimeWarning,
                      stacklevel=3)


class Prediction(NamedTuple):
    """Open-loop prediction: ``z_means (*b, H, Dz)``, ``z_covs (*b, H, Dz, Dz)``,
    ``a_means (*b, H, Da)``, decoded ``images (*b, H, C, H, W)``, the ``A, B`` used and the
    dynamics ``state`` at the end."""

    z_means: Tensor
    z_covs: Tensor
    a_means: Tensor
    images: Tensor
    A: Tensor
    B: Tensor
    state: DynamicsState


@GUIDES.register("diag_normal")
class DiagNormalGuide(nn.Module):
    """``q(a_k | x_k) = N(mu_phi(x_k), diag sigma_phi(x_k)^2)`` (eq. 5)."""

    def __init__(self, config):
        super().__init__()

    def forward(self, mean: Tensor, scale: Tensor) -> dist.TorchDistribution:
        """``mean, scale (*b, T, Da)`` -> batch ``(*b, T)``, event ``(Da,)``."""
        return dist.Normal(mean, scale).to_event(1)


@GUIDES.register("delta")
class DeltaGuide(nn.Module):
    """``q(a_k | x_k) = delta(mu_phi(x_k))``: a point estimate, so the bound becomes the
    regularised autoencoder objective ``log p(x | a) + log p(a | u)``."""

    def __init__(self, config):
        super().__init__()

    def forward(self, mean: Tensor, scale: Tensor) -> dist.TorchDistribution:
        return dist.Delta(mean, event_dim=1)


def _site_scale(scale: float, name: str):
    """``poutine.scale`` for a positive weight; a zero weight drops the site (Pyro's scale
    must be positive), identically in model and guide. ``name`` says what ``scale`` is."""
    if not (scale >= 0 and math.isfinite(scale)):
        raise ValueError(f"{name}: got {scale}, expected a finite weight >= 0")
    if scale == 1:
        return contextlib.nullcontext()
    return poutine.scale(scale=scale) if scale > 0 else poutine.mask(mask=False)


def _inference(grad: bool):
    """``torch.no_grad()`` for the inference calls, unless the caller asks for the graph."""
    return contextlib.nullcontext() if grad else torch.no_grad()


@contextlib.contextmanager
def _numerics(model: "LatentDynamicsModel"):
    """Linear-algebra failures inside the block as one-line errors naming the checkpoint: a
    factorisation the filter needs failed, so the weights (a diverged training run?) give
    numbers it cannot use."""
    try:
        yield
    except (torch.linalg.LinAlgError, NumericalError) as err:
        what = f"checkpoint {model.source}" if model.source else "the model"
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise NumericalError(f"{what}: its dynamics give numbers the filter cannot use ({first}); "
                             "these weights may come from a diverged training run: load an earlier "
                             "checkpoint or retrain") from None


def _plugin(registry, name: str, config) -> nn.Module:
    module = registry.create(name, config)
    if not isinstance(module, nn.Module):
        raise ValueError(f"{registry.family} plugin {name!r} built a {type(module).__name__}, "
                         "expected a torch.nn.Module")
    return module


class LatentDynamicsModel(nn.Module):
    """Encoder, decoder, dynamics, likelihood and guide built from a :class:`ModelConfig`.

    Args:
        config: sizes and plugin names (default: the paper's pendulum model).
        encoder, decoder: modules to use instead of ``config.encoder`` / ``config.decoder``
            (same call contract as :mod:`lgssm_ppl.networks`).
    """

    def __init__(self, config: Optional[ModelConfig] = None, encoder: Optional[nn.Module] = None,
                 decoder: Optional[nn.Module] = None):
        super().__init__()
        self.config = config = ModelConfig() if config is None else config
        self.encoder = build_encoder(config.encoder, config) if encoder is None else encoder
        self.decoder = build_decoder(config.decoder, config) if decoder is None else decoder
        self.dynamics = _plugin(DYNAMICS, config.dynamics, config)
        if not isinstance(self.dynamics, LinearGaussianDynamics):
            raise ValueError(f"dynamics plugin {config.dynamics!r} must subclass "
                             "lgssm_ppl.dynamics.LinearGaussianDynamics")
        self.likelihood = _plugin(LIKELIHOODS, config.likelihood, config)
        self.q = _plugin(GUIDES, config.guide, config)
        self.novelty = NOVELTY.get(config.novelty)
        self.novelty_calibration: Optional[NoveltyCalibration] = None
        """The scores' training statistics (:class:`~lgssm_ppl.novelty.NoveltyCalibration`)."""
        self.source: Optional[str] = None
        """The checkpoint file the weights came from (set by :func:`lgssm_ppl.load_checkpoint`),
        named by the errors of arithmetic that these weights make fail."""

    # ------------------------------------------------------------------ inputs

    def _inputs(self, x: Tensor, u: Tensor, alpha: Optional[Tensor], mask: Optional[Tensor]
                ) -> tuple[Optional[Tensor], Optional[Tensor]]:
        """Check the batch; return the measurement weights (alpha times mask) and the mask."""
        c = self.config
        check_images(x, c.channels, c.image_size)
        if x.dim() != 5:
            raise ValueError(f"x: got shape {tuple(x.shape)}, expected (B, T, {c.channels}, "
                             f"{c.image_size}, {c.image_size}) with one batch dim")
        self._check_dtype(x)
        B, T = x.shape[:2]
        if B == 0 or T == 0:
            raise ValueError(f"x: got an empty batch of shape {tuple(x.shape)}, expected at least "
                             "one sequence (B >= 1) of at least one frame (T >= 1)")
        if not isinstance(u, Tensor) or tuple(u.shape) != (B, T - 1, c.u_dim):
            got = tuple(u.shape) if isinstance(u, Tensor) else type(u).__name__
            raise ValueError(f"u: got {got}, expected ({B}, {T - 1}, {c.u_dim}): one control "
                             "per transition")
        if u.dtype != x.dtype:
            raise ValueError(f"u: got {u.dtype} controls, expected {x.dtype} like x; convert "
                             f"with u.to(x.dtype)")
        if not torch.isfinite(u).all():
            bad = int((~torch.isfinite(u)).sum())
            raise ValueError(f"u: got {bad} non-finite control value(s) (NaN or inf), expected "
                             "finite controls")
        weights = None
        if alpha is not None:
            if not isinstance(alpha, Tensor) or tuple(alpha.shape) != (B, T) or \
                    alpha.dtype != x.dtype:
                got = tuple(alpha.shape) if isinstance(alpha, Tensor) else type(alpha).__name__
                raise ValueError(f"alpha: got {got}, expected a {x.dtype} tensor ({B}, {T})")
            if not torch.isfinite(alpha).all() or (alpha < 0).any():
                raise ValueError("alpha: expected finite weights >= 0")
            weights = alpha
        if mask is not None:
            if not isinstance(mask, Tensor) or tuple(mask.shape) != (B, T) or \
                    mask.dtype != torch.bool:
                got = (f"{tuple(mask.shape)} {mask.dtype}" if isinstance(mask, Tensor)
                       else type(mask).__name__)
                raise ValueError(f"mask: got {got}, expected a bool tensor ({B}, {T}), True "
                                 "where the frame is observed")
            weights = mask.to(x.dtype) if weights is None else weights * mask
        return weights, mask

    def _check_dtype(self, x: Tensor) -> None:
        """Images in the parameters' dtype; mixing them fails deep inside the networks."""
        param = next(self.parameters(), None)
        if param is not None and x.dtype != param.dtype:
            raise ValueError(f"x: got {x.dtype} images, expected {param.dtype} like the "
                             f"model's parameters; convert with x.to({param.dtype})")

    # ------------------------------------------------------------------ networks

    def encode(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """``x (*b, T, C, H, W)`` -> ``(a_mean, a_scale)``, each ``(*b, T, Da)`` (eq. 5)."""
        check_images(x, self.config.channels, self.config.image_size)
        self._check_dtype(x)
        return self.encoder(x)

    def decode(self, a: Tensor) -> Tensor:
        """``a (*b, T, Da)`` -> mean image ``(*b, T, C, H, W)`` (eq. 6)."""
        return self.decoder(a)

    def reconstruction_error(self, x: Tensor) -> Tensor:
        """``L_k = ||x_k - x_hat_k(a_k)||_F^2``, ``a_k`` the encoder mean (eq. 13); ``(*b, T)``."""
        return (x - self.decode(self.encode(x)[0])).square().sum((-3, -2, -1))

    def alpha(self, x: Tensor, L_train: float) -> Tensor:
        """Per-frame measurement weights ``(*b, T)`` of eq. 13 (the configured novelty plugin
        where it is a per-frame score of ``L``, else ``paper``). The robust pipeline, with every
        plugin and the stored calibration, is :meth:`filter_images`."""
        score = self.novelty if not isinstance(self.novelty, Novelty) else NOVELTY.get("paper")
        return score(self.reconstruction_error(x), L_train)

    def frame_statistics(self, x: Tensor) -> tuple[Tensor, Tensor, FrameStatistics]:
        """Encode ``x (*b, T, C, H, W)`` once: ``(a_mean, a_scale)`` each ``(*b, T, Da)`` and
        the :class:`~lgssm_ppl.novelty.FrameStatistics` (``L``, ``log sigma``) the scores read."""
        a, scale = self.encode(x)
        L = (x - self.decode(a)).square().sum((-3, -2, -1))
        return a, scale, FrameStatistics(L, scale.log())

    def filter_images(self, x: Tensor, u: Tensor, use_alpha: bool = True,
                      novelty: Optional[str] = None, relinearize_passes: Optional[int] = None,
                      *, grad: bool = False) -> tuple[Posterior, Tensor]:
        """The robust pipeline: encode ``x (*b, T, C, H, W)``, weigh each frame by the novelty
        plugin (eqs. 11-13) and filter with ``u (*b, T-1, Du)``.

        Per-frame scores are computed first; an innovation-gated plugin weighs frame k inside
        the filter, against the prediction from frames ``< k``. The calibration is
        ``self.novelty_calibration`` (set by :func:`lgssm_ppl.load_checkpoint`).

        Down-weighted frames are then re-linearised
        (:func:`~lgssm_ppl.filtering.filter_relinearized`: the dynamics network reads the
        smoothed mean where ``alpha < 1``), at most ``config.relinearize_passes`` times with
        ``config.relinearize_damping``, until no point moves by ``config.relinearize_tol``.

        Args:
            use_alpha: False filters every frame with ``alpha = 1``.
            novelty: a NOVELTY plugin name instead of ``config.novelty``.
            relinearize_passes: instead of ``config.relinearize_passes`` (0: the plain filter).
            grad: inference mode is the default: no autograd graph is recorded
                (``torch.no_grad``), so the results hold no graph and the fused C kernel may
                run. ``True`` runs under the caller's autograd mode, to differentiate through
                the filter.
        Returns:
            ``(posterior, alpha)``: the :class:`Posterior` (continue with :meth:`predict`) and
            the weight ``alpha (*b, T)`` each frame was filtered with.
        """
        with _inference(grad), _numerics(self):
            return self._filter_images(x, u, use_alpha, novelty, relinearize_passes)

    def _filter_images(self, x: Tensor, u: Tensor, use_alpha: bool, novelty: Optional[str],
                       relinearize_passes: Optional[int]) -> tuple[Posterior, Tensor]:
        check_images(x, self.config.channels, self.config.image_size)
        if x.shape[:-4].numel() == 0:
            raise ValueError(f"x: got an empty batch of shape {tuple(x.shape)}, expected at least "
                             "one sequence (*b, T, C, H, W) with every batch dim >= 1")
        a, _, stats = self.frame_statistics(x)
        if not use_alpha:
            return self.filter(a, u), torch.ones_like(stats.L)
        plugin = as_novelty(self.novelty if novelty is None else NOVELTY.get(novelty))
        cal = self.novelty_calibration
        if cal is None:
            raise ValueError("filter_images: the model has no novelty calibration; load it with "
                             "lgssm_ppl.load_checkpoint from a calibrated checkpoint (`lgssm "
                             "calibrate CKPT`), or set model.novelty_calibration")
        alpha = plugin.frame_alpha(stats, cal)
        passes = self.config.relinearize_passes if relinearize_passes is None else relinearize_passes
        c = self.config
        post = filter_relinearized(self.dynamics, a, u, alpha, plugin.alpha_fn(cal), passes,
                                   c.relinearize_damping, c.relinearize_tol, by_share=plugin.share)
        used = post.alpha if post.alpha is not None else alpha
        return post, used.expand_as(stats.L)

    # ------------------------------------------------------------------ Pyro pair

    def model(self, x: Tensor, u: Tensor, alpha: Optional[Tensor] = None,
              mask: Optional[Tensor] = None, kl_scale: float = 1.0) -> Tensor:
        """Pyro model (module docstring); returns the sampled ``a (B, T, Da)``."""
        weights, mask = self._inputs(x, u, alpha, mask)
        pyro.module("lgssm", self)
        c = self.config
        with pyro.plate("sequences", x.shape[0], dim=-1):
            with _site_scale(kl_scale * c.kl_weight, "kl_scale * model.kl_weight"):
                a = pyro.sample("a", CollapsedLGSSM(self.dynamics, u, weights))
            px = self.likelihood(self.decode(a))
            if mask is not None:
                px = px.mask(mask)
            with _site_scale(c.recon_weight, "model.recon_weight"):
                pyro.sample("x", px.to_event(1), obs=x)
        return a

    def guide(self, x: Tensor, u: Tensor, alpha: Optional[Tensor] = None,
              mask: Optional[Tensor] = None, kl_scale: float = 1.0) -> Tensor:
        """Pyro guide ``q(a | x)`` (eq. 5), same signature as :meth:`model`."""
        _, mask = self._inputs(x, u, alpha, mask)
        pyro.module("lgssm", self)
        q = self.q(*self.encoder(x))
        if mask is not None:
            q = q.mask(mask)
        with pyro.plate("sequences", x.shape[0], dim=-1):
            with _site_scale(kl_scale * self.config.kl_weight, "kl_scale * model.kl_weight"):
                return pyro.sample("a", q.to_event(1))

    def loss_terms(self, x: Tensor, u: Tensor, alpha: Optional[Tensor] = None,
                   mask: Optional[Tensor] = None, kl_scale: float = 1.0) -> dict[str, Tensor]:
        """One-sample parts of the bound, each the mean over sequences: ``recon``
        ``E_q log p(x | a)``, ``log_prior`` ``log p(a | u)``, ``entropy`` ``-log q(a | x)``,
        ``kl = -(log_prior + entropy)`` and the weighted ``elbo`` the Pyro pair maximises."""
        weights, mask = self._inputs(x, u, alpha, mask)
        c = self.config
        q = self.q(*self.encoder(x))
        a = q.rsample()
        log_q = q.log_prob(a)
        recon = self.likelihood(self.decode(a)).log_prob(x)
        if mask is not None:
            log_q, recon = log_q * mask, recon * mask
        log_prior = CollapsedLGSSM(self.dynamics, u, weights).log_prob(a)
        log_q, recon = log_q.sum(-1), recon.sum(-1)
        elbo = c.recon_weight * recon + kl_scale * c.kl_weight * (log_prior - log_q)
        return {"recon": recon.mean(), "log_prior": log_prior.mean(),
                "entropy": -log_q.mean(), "kl": (log_q - log_prior).mean(), "elbo": elbo.mean()}

    # ------------------------------------------------------------------ inference, prediction

    def filter(self, a: Tensor, u: Tensor, alpha: Optional[Tensor] = None) -> Posterior:
        """Kalman filter of ``a (*b, T, Da)`` given ``u (*b, T-1, Du)`` with the learned
        dynamics and weights ``alpha (*b, T)`` (eqs. 9, 12); see :class:`Posterior`."""
        with _numerics(self):
            return filter_sequential(self.dynamics, a, u, alpha)

    def predict(self, posterior: Posterior, u_future: Tensor, *, grad: bool = False) -> Prediction:
        """Open-loop rollout from the last filtered state under ``u_future (*b, H, Du)``,
        ``u_future[..., 0, :]`` being the control applied after the last filtered frame.

        Like :meth:`filter_images` it records no autograd graph unless ``grad=True``."""
        with _inference(grad), _numerics(self):
            r = rollout(self.dynamics, posterior.means[..., -1, :], posterior.covs[..., -1, :, :],
                        posterior.state, u_future)
            _warn_if_diverged(r.covs)
            return Prediction(r.means, r.covs, r.a_means, self.decode(r.a_means), r.A, r.B,
                              r.state)

    def linearize(self, z0: Tensor, state: DynamicsState, u_plan: Tensor,
                  measurement: bool = False) -> tuple[Tensor, ...]:
        """``A (*b, T, Dz, Dz)``, ``B (*b, T, Dz, Du)`` along the mean trajectory from
        ``z0 (*b, Dz)`` under ``u_plan (*b, T, Du)``, for the MPC's QP (eq. 14). The QP uses
        the mean only, so no covariance is propagated (the same matrices as :meth:`predict`).
        With ``measurement=True`` also ``C (*b, T, Da, Dz)``, step ``k``'s measurement matrix
        of ``z_{k+1}`` (the predicted measurement is ``C_k z_{k+1}``)."""
        r = rollout(self.dynamics, z0, None, state, u_plan)
        return (r.A, r.B, r.C) if measurement else (r.A, r.B)
