"""A goal-image cost for the latent MPC: distance between blurred images.

The measurement ``a`` a model learns is an embedding of the images, and distances in it need
not grow with the distance in the world (on the shipped pendulum model it folds back far from
upright, where the MPC stalls). Two sharp images of a thin pole stop overlapping a few degrees
apart; blurred ones overlap over a wider range, so the distance between the blurred decoded
frame and the blurred goal frame keeps growing away from the goal (figures: the docs' control
settings page).

:class:`ImageGoalCost` is that cost on the model's predicted measurements,
``Σ_k s ‖G(decode(a_k)) - G(x_g)‖²``, for
:meth:`lgssm_ppl.control.planner.search.LatentMPC.plan`; each QP uses its Gauss-Newton
expansion at the plan (decoder Jacobian by central differences).
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from lgssm_ppl.control.planner.problem import MeasurementCost, MeasurementGoal

__all__ = ["ImageGoalCost", "gaussian_blur", "blur_rows"]


def blur_rows(n: int, sigma: float, stride: int = 1, dtype=torch.float32) -> Tensor:
    """``(ceil(n / stride), n)``: row ``i`` is a Gaussian of std ``sigma`` centred on pixel
    ``i * stride``, cut at 4 sigma and normalised as the full kernel is (so zero padding
    darkens the borders)."""
    centres = torch.arange(0, n, stride, dtype=torch.float64)
    offset = torch.arange(n, dtype=torch.float64)[None] - centres[:, None]
    reach = int(np.ceil(4 * sigma))  # the kernel is cut at 4 sigma
    k = torch.exp(-0.5 * (offset / sigma) ** 2) * (offset.abs() <= reach)
    r = torch.arange(-reach, reach + 1, dtype=torch.float64)
    return (k / torch.exp(-0.5 * (r / sigma) ** 2).sum()).to(dtype)


def gaussian_blur(x: Tensor, sigma: float, stride: int = 1) -> Tensor:
    """``x (N, C, H, W)`` blurred by a Gaussian of std ``sigma`` pixels, zero-padded (the
    background is black), sampled every ``stride`` pixels: ``K_h x K_wᵀ`` with
    :func:`blur_rows` as ``K``, two small matrix products instead of a convolution with a
    kernel 8 sigma wide."""
    Kh = blur_rows(x.shape[-2], sigma, stride, x.dtype).to(x.device)
    Kw = blur_rows(x.shape[-1], sigma, stride, x.dtype).to(x.device)
    return Kh @ x @ Kw.T


class ImageGoalCost(MeasurementCost):
    """``Σ_k scale · ‖G(decode(a_k)) - G(x_g)‖²`` over a plan's predicted measurements.

    Args:
        decode: the model's decoder mean, ``a (N, Da) -> images (N, C, H, W)``.
        goal_image: ``(C, H, W)`` float tensor in [0, 1], the goal frame.
        da: measurement size.
        blur: the Gaussian's std as a fraction of the image width (0.15: ~5 pixels at 32).
        scale: weight of the squared image distance (the control weight ``R_mpc`` is
            measured against it).
        ridge: weight of ``‖z - z_g‖²`` (:class:`lgssm_ppl.control.planner.problem.MeasurementGoal`).
        eps: step of the central differences of the decoder, in measurement units.
    """

    def __init__(self, decode, goal_image: Tensor, da: int, blur: float = 0.15,
                 scale: float = 1000.0, ridge: float = 1e-4, eps: float = 0.02):
        if goal_image.dim() != 3:
            raise ValueError(f"goal_image: got shape {tuple(goal_image.shape)}, expected (C, H, W)")
        for name, value in (("blur", blur), ("scale", scale), ("eps", eps)):
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name}: expected a positive number, got {value!r}")
        if not (np.isfinite(ridge) and ridge >= 0):
            raise ValueError(f"ridge: expected a number >= 0, got {ridge!r}")
        self.decode, self.da = decode, int(da)
        self.scale, self.ridge, self.eps = float(scale), float(ridge), float(eps)
        self.sigma = float(blur) * goal_image.shape[-1]
        # a blurred image varies on the scale of sigma: sampled every sigma / 2 pixels it
        # keeps its shape, with far fewer pixels to compare
        self.stride = max(1, int(self.sigma // 2))
        self.dtype = goal_image.dtype
        with torch.no_grad():
            self._goal = self._blurred(goal_image[None]).double()

    def _blurred(self, images: Tensor) -> Tensor:
        if getattr(self, "_K", None) is None or self._K[0].dtype != images.dtype:
            H, W = images.shape[-2:]
            self._K = (blur_rows(H, self.sigma, self.stride, images.dtype),
                       blur_rows(W, self.sigma, self.stride, images.dtype).T.contiguous())
        return (self._K[0] @ images @ self._K[1]).flatten(1)

    @torch.no_grad()
    def _features(self, a: np.ndarray) -> Tensor:
        """``(N, P)`` blurred decoded images (float64) of ``a (N, Da)``."""
        x = self.decode(torch.as_tensor(a, dtype=self.dtype))
        return self._blurred(x).double()

    def _check(self, a) -> np.ndarray:
        a = np.asarray(a, dtype=np.float64)
        if a.ndim != 2 or a.shape[1] != self.da or not np.isfinite(a).all():
            raise ValueError(f"measurements: got shape {a.shape}, expected finite (T, {self.da})")
        return a

    def value(self, a) -> float:
        r = self._features(self._check(a)) - self._goal
        return self.scale * float(r.square().sum())

    def values(self, a) -> np.ndarray:
        return self.step_values(a).sum(1)

    def step_values(self, a) -> np.ndarray:
        a = np.asarray(a, dtype=np.float64)
        if a.ndim != 3 or a.shape[2] != self.da or not np.isfinite(a).all():
            raise ValueError(f"measurements: got shape {a.shape}, expected finite (N, T, {self.da})")
        r = self._features(a.reshape(-1, self.da)) - self._goal
        return self.scale * r.square().sum(1).reshape(a.shape[:2]).numpy()

    def expand(self, a) -> MeasurementGoal:
        a = self._check(a)
        T, D = a.shape
        steps = self.eps * np.eye(D)
        # one decoder call: a, then a ± eps e_i for each measurement direction
        batch = np.concatenate([a] + [a + s for s in steps] + [a - s for s in steps])
        f = self._features(batch).reshape(1 + 2 * D, T, -1)
        r = (f[0] - self._goal).numpy()  # (T, P)
        J = ((f[1:1 + D] - f[1 + D:]) / (2.0 * self.eps)).permute(1, 2, 0).numpy()  # (T, P, D)
        JtJ = np.swapaxes(J, 1, 2) @ J  # (T, D, D)
        Jtr = np.einsum("tpd,tp->td", J, r)
        # Gauss-Newton: ‖r + J (a' - a)‖² = (a' - t)ᵀ JᵀJ (a' - t) + const, t = a - (JᵀJ)⁻¹ Jᵀr;
        # a little Levenberg damping where the blurred image barely moves with a
        damp = 1e-6 * np.trace(JtJ, axis1=1, axis2=2)[:, None, None] * np.eye(D) + 1e-12 * np.eye(D)
        target = a - np.linalg.solve(JtJ + damp, Jtr[..., None])[..., 0]
        return MeasurementGoal(target, self.scale * JtJ, self.ridge)
