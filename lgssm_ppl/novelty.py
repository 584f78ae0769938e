"""Novelty scores: the measurement weight ``alpha_k`` of each frame (eqs. 11-13).

The filter uses ``R_k = R / alpha_k`` (eq. 12): ``alpha_k = 1`` is an ordinary measurement,
``alpha_k -> 0`` removes it, ``alpha_k = 0`` skips it exactly. A NOVELTY plugin is either

* a per-frame function ``score(L, L_train, max_alpha=MAX_ALPHA) -> alpha (*batch, T)`` of the
  reconstruction errors ``L_k = ||x_k - x_hat_k(a_k)||^2`` (``a_k`` the encoder mean) and the
  training mean ``L_train`` (the paper's plugins and any third-party function), or
* a :class:`Novelty`: a documented map from one or more scores to ``alpha``, each calibrated on
  the training frames (:class:`NoveltyCalibration`, stored in the checkpoint).

Reproduction (uncalibrated, per frame):

- ``paper``: ``alpha_k = log(1 + L_train / L_k)`` (eq. 13); a frame as good as the training set
  average gets ``log 2``, a frame with a large error gets ``~ L_train / L_k -> 0``.
- ``released``: the authors' code scales ``R_k = alpha'_k R`` with
  ``alpha'_k = 10 log(1 + L_k / L_train)``; as the filter's weight that is
  ``alpha_k = 1 / alpha'_k``. A perfect reconstruction (``L_k -> 0``) would give an infinite
  weight under either score; ``max_alpha`` caps it.

Calibrated (each score ``s_k >= 0``, larger = more novel, with ``tau`` its ``quantile`` over the
training frames, so that clean frames get ``alpha = 1`` with probability ``quantile``):

- ``innovation``: ``s_k = d_k^2 = r_k^T S_k^{-1} r_k``, the squared Mahalanobis distance of the
  innovation ``r_k = a_k - C_k m_k^-`` with ``S_k = C_k P_k^- C_k^T + R`` (``chi^2_Da`` for a
  model that fits); ``alpha_k = min(1, tau_k / d_k^2)``, a Student-t / Huber style weight
  computed *inside* the filter, so frame k is judged against the prediction from the frames
  before it. ``tau_k`` is pooled over frames 2.. of the training windows and raised, for the
  first :data:`INNOVATION_STEPS` frames, to each index's own quantile where that is larger
  (frame 1 is predicted by the prior, frame 2 before any velocity is seen: a learned filter's
  ``d^2`` there is heavier than later on). A
  rejected frame leaves ``P`` to grow, so the gate widens until the filter re-acquires.
- ``scale``: ``s_k`` the squared Mahalanobis distance of the encoder's ``log sigma_phi(x_k)``
  ``(Da,)`` from its training mean and covariance (two-sided: the encoder's posterior scale
  moves on frames unlike its training set, fig. 6); ``alpha_k = min(1, tau / s_k)``.
- ``recon``: eq. 13 calibrated: ``alpha_k = min(1, log(1 + tau / L_k) / log 2)``, i.e. 1 up to
  the training quantile of ``L`` (:data:`RECON_QUANTILE`, 0.9: the map falls slowly past it)
  and ``~ tau / (L_k log 2)`` beyond.
- ``combined``: ``min`` of ``innovation``, ``scale`` and ``recon``: each catches failures the
  others miss (a clean frame from the wrong time reconstructs perfectly; a uniformly dark frame
  may sit close to the prediction's measurement).

``alpha_k < ALPHA_FLOOR`` becomes exactly 0 (the frame is skipped): a weight that small only
moves the state by noise.

- ``combined_share``: ``combined`` with its per-frame scores read as the *share* of the
  correction a frame keeps. ``R_k = R / alpha_k`` keeps nearly all of a frame's correction
  where the prediction is wide (the gain along a direction ``l`` times the noise is
  ``l / (l + 1 / alpha)``: after one pendulum frame ``l ~ 200``, and a frame weighed 0.1 still
  moves the state by 95 % of its correction); :func:`correction_alpha` turns the share into the
  ``alpha_k`` that moves it by that share whatever the prediction's spread. Each map is raised
  to :data:`SHARPNESS` past its threshold, ``recon``'s flat up to :data:`RECON_KNEE` times it,
  and the share decided at :data:`DECISION` (0 or 1: a partial share of a frame met by a wide
  prediction leaves a confident, wrong state); the gate's weight is ``combined``'s, on ``R``. Measurements and its cost on clean frames:
  docs/design/alpha-share.md.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Callable, Optional

import torch
from torch import Tensor

from lgssm_ppl.filtering import filter_sequential, prior_ratio
from lgssm_ppl.plugins import NOVELTY

__all__ = ["MAX_ALPHA", "ALPHA_FLOOR", "QUANTILE", "RECON_QUANTILE", "INNOVATION_STEPS", "SHARPNESS",
           "RECON_KNEE", "DECISION", "check_quantile", "paper_score", "released_score",
           "correction_alpha",
           "FrameStatistics", "NoveltyCalibration", "Novelty", "as_novelty", "mahalanobis_sq",
           "fit_calibration", "measure_novelty_calibration"]

MAX_ALPHA = 1e3
"""Largest weight a frame can get: ``R_k >= R / 1000`` keeps the update well conditioned."""


def _check(L: Tensor, L_train: float) -> Tensor:
    L_train = float(L_train)
    if not L_train > 0:
        raise ValueError(f"L_train: got {L_train}, expected the positive mean reconstruction "
                         "error of the training set (calibrate the checkpoint first)")
    if not isinstance(L, Tensor) or not L.is_floating_point():
        raise ValueError(f"L: expected a float tensor of reconstruction errors (*batch, T), "
                         f"got {type(L).__name__ if not isinstance(L, Tensor) else L.dtype}")
    if not torch.isfinite(L).all() or (L < 0).any():
        raise ValueError("L: got negative or non-finite reconstruction errors, expected "
                         "finite values >= 0")
    return L


@NOVELTY.register("paper")
def paper_score(L: Tensor, L_train: float, max_alpha: float = MAX_ALPHA) -> Tensor:
    """``alpha_k = min(log(1 + L_train / L_k), max_alpha)`` (eq. 13)."""
    L = _check(L, L_train)
    # alpha = log(1 + L_train / L); L = 0 divides to inf, which the cap turns into max_alpha
    return torch.log1p(float(L_train) / L).clamp(max=max_alpha)


@NOVELTY.register("released")
def released_score(L: Tensor, L_train: float, max_alpha: float = MAX_ALPHA) -> Tensor:
    """``alpha_k = min(1 / (10 log(1 + L_k / L_train)), max_alpha)`` (released code)."""
    L = _check(L, L_train)
    # alpha' = 10 log(1 + L / L_train); R_k = alpha' R, i.e. alpha = 1 / alpha'
    return (1.0 / (10.0 * torch.log1p(L / float(L_train)))).clamp(max=max_alpha)


# ---------------------------------------------------------------------------------------------
# calibrated scores

ALPHA_FLOOR = 0.02
"""Weights below this are set to exactly 0: the frame is skipped (``alpha = 0`` is exact)."""

QUANTILE = 0.99
"""Default calibration quantile of ``scale`` and ``innovation``: 99 % of clean training frames
get ``alpha = 1`` from each."""

SHARPNESS = 2.0
"""``combined_share``: power of each score's map past its threshold, ``min(1, tau / s) ** 2``
(a score at twice its threshold leaves a quarter)."""

RECON_KNEE = 2.0
"""``combined_share``: its ``recon`` map is flat up to this many times the threshold (the
:data:`RECON_QUANTILE` of the training ``L``, which held-out clean frames pass on about a fifth
of frames and twice of it on about 1 %)."""

DECISION = 0.5
"""``combined_share``: a frame whose share is below this is skipped, the others are used whole."""

INNOVATION_STEPS = 12
"""Frames at the start of a window whose innovation threshold may be raised to its own index's
quantile (where a calibration set has at least ``10 / (1 - quantile)`` windows)."""

RECON_QUANTILE = 0.9
"""Default calibration quantile of ``recon``. Its map ``log(1 + tau / L) / log 2`` falls slowly
past ``tau`` (0.78 at ``1.4 tau``), so a frame just beyond the threshold keeps most of its
weight, while a corruption that raises ``L`` only a little (stripes, a black occluder) is told
from clean frames (measurements: docs/design/novelty.md, ``bench/novelty.py``)."""


@dataclass(frozen=True)
class FrameStatistics:
    """What a frame shows before filtering: ``L (*b, T)`` reconstruction errors (eq. 13) and
    ``log_scale (*b, T, Da)``, the encoder's ``log sigma_phi(x_k)`` (eq. 5)."""

    L: Tensor
    log_scale: Tensor


@dataclass(frozen=True)
class NoveltyCalibration:
    """Each score's training-set statistics, stored in the checkpoint as :meth:`to_dict`.

    Attributes:
        L_train: mean reconstruction error over the training frames (eq. 13).
        quantile: the quantile the ``scale`` and ``innovation`` thresholds are taken at
            (:data:`QUANTILE`).
        recon_quantile: the quantile of the ``recon`` threshold (:data:`RECON_QUANTILE`;
            None in a checkpoint whose ``recon`` was taken at ``quantile``).
        recon: quantile of ``L``; ``scale``: quantile of the ``log sigma`` Mahalanobis distance,
            with ``scale_mean (Da,)``, ``scale_precision (Da, Da)`` its training mean and
            inverse covariance; ``innovation_first``: quantile of ``d^2`` over frame 1
            (predicted by the prior); ``innovation``: over frames 2.. pooled;
            ``innovation_steps``: the threshold of each frame index ``0 .. K-1`` of a run, each
            index's own quantile where larger than the pooled one (None in a checkpoint
            calibrated without it, and for calibration sets too small for it). See :meth:`innovation_threshold`.
        frames: how many training frames were measured.
    None where not measured (a checkpoint may carry ``L_train`` alone).
    """

    L_train: Optional[float] = None
    quantile: Optional[float] = None
    recon_quantile: Optional[float] = None
    recon: Optional[float] = None
    scale: Optional[float] = None
    scale_mean: Optional[list] = None
    scale_precision: Optional[list] = None
    innovation: Optional[float] = None
    innovation_first: Optional[float] = None
    innovation_steps: Optional[list] = None
    frames: Optional[int] = None

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "NoveltyCalibration":
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known})

    def innovation_threshold(self, k: int) -> float:
        """``tau_k`` of the innovation gate for frame index ``k`` (0-based) of a filtered run:
        its own where ``innovation_steps`` covers ``k``, else ``innovation_first`` for frame 0
        and ``innovation`` after it."""
        if self.innovation_steps is not None and k < len(self.innovation_steps):
            return float(self.innovation_steps[k])
        self.need("innovation", "innovation_first")
        return float(self.innovation_first if k == 0 else self.innovation)

    def summary(self) -> str:
        """The thresholds on one line, as ``lgssm calibrate`` prints them."""
        def f(v):
            return "-" if v is None else f"{v:.3g}"
        parts = [f"recon {f(self.recon)} (q {f(self.recon_quantile)})",
                 f"scale {f(self.scale)} (q {f(self.quantile)})"]
        if self.innovation_steps:
            steps = " ".join(f(v) for v in self.innovation_steps)
            parts.append(f"innovation frames 1-{len(self.innovation_steps)}: {steps}; "
                         f"after: {f(self.innovation)}")
        else:
            parts.append(f"innovation frame 1: {f(self.innovation_first)}; after: "
                         f"{f(self.innovation)}")
        return ", ".join(parts) + f"; {self.frames or 0} frames"

    def need(self, *names: str) -> None:
        missing = [n for n in names if getattr(self, n) is None]
        if missing:
            raise ValueError(f"novelty calibration lacks {', '.join(missing)}; run `lgssm calibrate "
                             "CKPT` (or lgssm_ppl.calibrate) to measure every score on the training set")


def mahalanobis_sq(r: Tensor, S: Tensor) -> Tensor:
    """``r^T S^{-1} r`` for ``r (*b, D)``, ``S (*b, D, D)`` positive definite, by Cholesky."""
    L = torch.linalg.cholesky(S)
    # y = L^{-1} r, so |y|^2 = r^T S^{-1} r
    y = torch.linalg.solve_triangular(L, r.unsqueeze(-1), upper=False)
    return y.squeeze(-1).square().sum(-1)


def _floor(alpha: Tensor) -> Tensor:
    return torch.where(alpha < ALPHA_FLOOR, torch.zeros_like(alpha), alpha)


def _inverse_weight(s: Tensor, tau: float) -> Tensor:
    # alpha = min(1, tau / s); s = 0 divides to inf, clamped to 1
    return (float(tau) / s).clamp(max=1.0)


def correction_alpha(share: Tensor, pred_cov: Tensor, C: Tensor, R: Tensor) -> Tensor:
    """The filter's weight ``alpha`` (``R_k = R / alpha``, eq. 12) under which a frame moves the
    state by ``share`` (in [0, 1]) of the correction it makes with ``alpha = 1``:
    ``alpha = share / (1 + (1 - share) lambda)``, ``lambda`` the :func:`prior_ratio`.

    Along an eigen-direction ``l`` of ``L^{-1} C P^- C^T L^{-T}`` the gain is
    ``alpha l / (alpha l + 1)``: this ``alpha`` makes it ``share * l / (l + 1)`` exactly at
    ``l = lambda``, and less than that share along the others. ``share = 1`` gives 1,
    ``share = 0`` gives 0 (the frame skipped)."""
    share = share.clamp(0.0, 1.0)
    lam = prior_ratio(pred_cov, C, R).to(share.dtype)
    return share / (1.0 + (1.0 - share) * lam)


def recon_alpha(stats: FrameStatistics, cal: NoveltyCalibration) -> Tensor:
    """``min(1, log(1 + tau_L / L_k) / log 2)``: eq. 13 with its threshold calibrated."""
    cal.need("recon")
    return (torch.log1p(float(cal.recon) / stats.L) / math.log(2.0)).clamp(max=1.0)


def scale_statistic(log_scale: Tensor, cal: NoveltyCalibration) -> Tensor:
    """Squared Mahalanobis distance ``(*b, T)`` of ``log sigma_phi (*b, T, Da)`` from training."""
    cal.need("scale_mean", "scale_precision")
    mu = log_scale.new_tensor(cal.scale_mean)
    P = log_scale.new_tensor(cal.scale_precision)
    d = log_scale - mu
    return ((d @ P) * d).sum(-1)


def scale_alpha(stats: FrameStatistics, cal: NoveltyCalibration) -> Tensor:
    """``min(1, tau_s / s_k)`` with ``s_k`` the :func:`scale_statistic`."""
    cal.need("scale")
    return _inverse_weight(scale_statistic(stats.log_scale, cal), cal.scale)


def share_frame(stats: FrameStatistics, cal: NoveltyCalibration) -> Tensor:
    """``combined_share``'s per-frame share: the minimum of
    ``min(1, log(1 + k tau_L / L_k) / log 2) ** SHARPNESS`` (``k`` the :data:`RECON_KNEE`) and
    ``min(1, tau_s / s_k) ** SHARPNESS``."""
    cal.need("recon", "scale")
    recon = (torch.log1p(RECON_KNEE * float(cal.recon) / stats.L) / math.log(2.0)).clamp(max=1.0)
    scale = _inverse_weight(scale_statistic(stats.log_scale, cal), cal.scale)
    return torch.minimum(recon, scale) ** SHARPNESS


def share_decision(stats: FrameStatistics, cal: NoveltyCalibration) -> Tensor:
    """``combined_share``'s per-frame share: 1 where :func:`share_frame` is at least
    :data:`DECISION`, else 0. A partial share of a frame met by a wide prediction leaves the
    state part way to the prediction with a covariance that says it is sure; a frame the
    scores judge more likely wrong than not is skipped, the others are used whole."""
    s = share_frame(stats, cal)
    return (s >= DECISION).to(s.dtype)


def innovation_statistic(pred_mean: Tensor, pred_cov: Tensor, a: Tensor, C: Tensor,
                         R: Tensor) -> Tensor:
    """``d^2 = r^T S^{-1} r``, ``r = a - C m^-``, ``S = C P^- C^T + R`` ``(*b,)``."""
    r = a - (C @ pred_mean.unsqueeze(-1)).squeeze(-1)
    S = C @ pred_cov @ C.mT + R
    return mahalanobis_sq(r, 0.5 * (S + S.mT))


@dataclass(frozen=True)
class Novelty:
    """A calibrated NOVELTY plugin: ``alpha_k = min(frame(stats)_k, gate(d_k^2))``.

    Attributes:
        name: registry name.
        frame: ``(FrameStatistics, NoveltyCalibration) -> alpha (*b, T)`` computed before
            filtering, or None.
        gate: whether the innovation gate weighs each frame inside the filter.
        share: whether ``frame`` is the share of the correction each frame keeps, turned into
            the filter's weight against its one-step prediction (:func:`correction_alpha`);
            otherwise it is the weight itself.
    """

    name: str
    frame: Optional[Callable[[FrameStatistics, NoveltyCalibration], Tensor]] = None
    gate: bool = False
    share: bool = False

    def frame_alpha(self, stats: FrameStatistics, cal: NoveltyCalibration) -> Optional[Tensor]:
        return None if self.frame is None else _floor(self.frame(stats, cal))

    def alpha_fn(self, cal: NoveltyCalibration):
        """The filter's :data:`lgssm_ppl.dynamics.AlphaFn` for the gate (None without one):
        ``min(alpha_in, min(1, tau_k / d_k^2))``, ``tau_k`` of
        :meth:`NoveltyCalibration.innovation_threshold` for the k-th frame it is called on."""
        if self.share:
            return self._share_fn(cal)
        if not self.gate:
            return None
        cal.need("innovation", "innovation_first")
        count = [0]

        def alpha_fn(pred_mean, pred_cov, a, C, R, alpha):
            tau = cal.innovation_threshold(count[0])
            count[0] += 1
            g = _floor(_inverse_weight(innovation_statistic(pred_mean, pred_cov, a, C, R), tau))
            return g if alpha is None else torch.minimum(g, alpha)

        return alpha_fn

    def _share_fn(self, cal: NoveltyCalibration):
        """``alpha_k = min(correction_alpha(share_k), min(1, tau_k / d_k^2))`` with the gate
        (``combined``'s), ``correction_alpha(share_k)`` without: the share is evidence about the
        frame alone, the gate's Student-t weight judges it against a prediction that is wide
        early in a window, so it stays a weight on ``R``."""
        if self.gate:
            cal.need("innovation", "innovation_first")
        count = [0]

        def alpha_fn(pred_mean, pred_cov, a, C, R, alpha):
            share = torch.ones(pred_mean.shape[:-1], dtype=pred_mean.dtype) if alpha is None else alpha
            out = correction_alpha(share, pred_cov, C, R)
            if self.gate:
                tau = cal.innovation_threshold(count[0])
                d2 = innovation_statistic(pred_mean, pred_cov, a, C, R)
                out = torch.minimum(_floor(_inverse_weight(d2, tau)), out)
            count[0] += 1
            return out

        return alpha_fn


def as_novelty(plugin) -> Novelty:
    """A :class:`Novelty` for any NOVELTY plugin: a per-frame ``score(L, L_train)`` function is
    wrapped to read ``L`` and the calibration's ``L_train``."""
    if isinstance(plugin, Novelty):
        return plugin

    def frame(stats: FrameStatistics, cal: NoveltyCalibration) -> Tensor:
        cal.need("L_train")
        return plugin(stats.L, cal.L_train)

    return _Uncalibrated(getattr(plugin, "__name__", repr(plugin)), frame)


@dataclass(frozen=True)
class _Uncalibrated(Novelty):
    """A per-frame score used as is (no floor): the paper's weights can exceed 1."""

    def frame_alpha(self, stats, cal):
        return self.frame(stats, cal)


def _min_frame(stats: FrameStatistics, cal: NoveltyCalibration) -> Tensor:
    return torch.minimum(recon_alpha(stats, cal), scale_alpha(stats, cal))


NOVELTY.register("innovation", Novelty("innovation", gate=True))
NOVELTY.register("scale", Novelty("scale", scale_alpha))
NOVELTY.register("recon", Novelty("recon", recon_alpha))
NOVELTY.register("combined", Novelty("combined", _min_frame, gate=True))
NOVELTY.register("combined_share", Novelty("combined_share", share_decision, gate=True, share=True))


def _quantile(x: Tensor, q: float) -> float:
    x = x.double().flatten()
    return float(torch.quantile(x, q)) if x.numel() <= 16_000_000 else float(x.sort().values[int(q * (x.numel() - 1))])


def check_quantile(q: float, name: str = "quantile") -> None:
    """A calibration quantile must be in [0.5, 1): a ValueError naming ``name`` otherwise."""
    if not 0.5 <= q < 1:
        raise ValueError(f"{name}: got {q}, expected in [0.5, 1) (the share of clean frames "
                         "that keep alpha = 1)")


def fit_calibration(L: Tensor, log_scale: Tensor, d2: Tensor,
                    quantile: float = QUANTILE,
                    recon_quantile: float = RECON_QUANTILE,
                    steps: int = INNOVATION_STEPS) -> NoveltyCalibration:
    """Thresholds from clean training frames: ``L (N,)``, ``log_scale (N, Da)`` and the
    innovation ``d^2 (W, T)`` of ``W`` windows of ``T`` frames (an ungated filter); ``recon``
    at ``recon_quantile``, the others at ``quantile``. Frame 1's innovation threshold is its
    own; the others' is pooled over frames 2..T, and raised to each frame index's own quantile
    for the first ``min(steps, T)`` frames where that is larger and ``W >= 10 / (1 - quantile)``
    (ten windows expected above each): the start of a window, where a learned filter's ``d^2``
    is heavier than later on. No threshold is tighter than the pooled one, since a closed-loop
    run goes on far past the training windows, where a per-index threshold of late frames
    rejects clean frames (docs/design/novelty.md)."""
    check_quantile(quantile)
    check_quantile(recon_quantile, "recon_quantile")
    if d2.dim() != 2 or d2.shape[0] == 0 or d2.shape[1] == 0:
        raise ValueError(f"d2: got shape {tuple(d2.shape)}, expected (windows, frames), non-empty")
    ls = log_scale.double().reshape(-1, log_scale.shape[-1])
    mu = ls.mean(0)
    cov = torch.cov(ls.T).reshape(ls.shape[1], ls.shape[1])
    cov = cov + 1e-9 * cov.diagonal().mean().clamp(min=1e-12) * torch.eye(ls.shape[1], dtype=cov.dtype)
    prec = torch.linalg.inv(cov)
    partial = NoveltyCalibration(scale_mean=mu.tolist(), scale_precision=prec.tolist())
    s = scale_statistic(ls, partial)
    W, T = d2.shape
    per_index = W * (1.0 - quantile) >= 10.0 and T > 1
    first = _quantile(d2[:, 0], quantile)
    pooled = _quantile(d2[:, 1:] if T > 1 else d2, quantile)
    # never tighter than the pooled threshold: a closed-loop run goes on far past the training
    # windows, and its d^2 there is not in the calibration set
    own = ([first] + [max(_quantile(d2[:, k], quantile), pooled) for k in range(1, min(steps, T))]
           if per_index else None)
    return NoveltyCalibration(
        L_train=float(L.double().mean()), quantile=float(quantile),
        recon_quantile=float(recon_quantile), recon=_quantile(L, recon_quantile),
        scale=_quantile(s, quantile), scale_mean=mu.tolist(), scale_precision=prec.tolist(),
        innovation=pooled, innovation_first=first,
        innovation_steps=own,
        frames=int(L.numel()))


@torch.no_grad()
def measure_novelty_calibration(model, batches, quantile: float = QUANTILE,
                                recon_quantile: float = RECON_QUANTILE) -> NoveltyCalibration:
    """Every score of :func:`fit_calibration` over clean training windows.

    Args:
        model: a :class:`~lgssm_ppl.model.LatentDynamicsModel`.
        batches: iterable of ``(x (B, T, C, H, W), u (B, T-1, Du))``; non-overlapping windows,
            so that each frame counts once.
    """
    Ls, scales, d2s = [], [], []
    for x, u in batches:
        a, _, stats = model.frame_statistics(x)
        d2 = []

        def record(pred_mean, pred_cov, a_k, C, R, alpha):
            d2.append(innovation_statistic(pred_mean, pred_cov, a_k, C, R))
            return torch.ones_like(d2[-1])

        filter_sequential(model.dynamics, a, u, None, record)  # ungated: alpha = 1
        Ls.append(stats.L.flatten())
        scales.append(stats.log_scale.reshape(-1, stats.log_scale.shape[-1]))
        d2s.append(torch.stack(d2, -1).reshape(-1, len(d2)))
    if not Ls:
        raise ValueError("cannot calibrate the novelty scores on an empty training split")
    if len({d.shape[1] for d in d2s}) > 1:
        raise ValueError("calibration windows must all have the same number of frames, got "
                         f"{sorted({d.shape[1] for d in d2s})}")
    return fit_calibration(torch.cat(Ls), torch.cat(scales), torch.cat(d2s), quantile,
                           recon_quantile)


def calibrated_plugin(model) -> Optional[str]:
    """The name of ``model``'s NOVELTY plugin when its calibration covers every score the
    plugins read, else None: a model calibrated with ``L̄_train`` alone has α from eq. 13."""
    cal = getattr(model, "novelty_calibration", None)
    full = cal is not None and None not in (cal.recon, cal.scale, cal.innovation, cal.innovation_first)
    return model.config.novelty if full else None
