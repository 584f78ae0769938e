"""The eq.-14 problem: its checked inputs, the cost on the latent or on the predicted
measurement, and the linear model's rollout.

A cost on the model's *predicted measurement* instead of the latent (:class:`MeasurementGoal`):
``Σ_k ‖C_k z_{k+1} - a_g‖²_W + ρ ‖z_{k+1} - z_g‖² + u_kᵀ R u_k`` with ``C_k`` the learned
measurement matrix along the plan. For fixed ``C_k`` it is eq. 14 with a per-step weight
``Q_k = C_kᵀ W C_k + ρ I`` and per-step goal ``z_{g,k} = Q_k⁻¹ (C_kᵀ W a_g + ρ z_g)`` (up to a
constant), which is what the QP solves; the cost the line search compares is the measurement
cost itself. A :class:`MeasurementCost` is a nonlinear cost of the predicted measurements,
expanded to a :class:`MeasurementGoal` around each plan (Gauss-Newton).
"""
from __future__ import annotations

from typing import NamedTuple, Optional

import numpy as np

from lgssm_ppl.control.planner.config import MPCConfig

__all__ = ["MeasurementGoal", "MeasurementCost", "compose_action_repeat"]

class MeasurementGoal(NamedTuple):
    """The goal of a cost on the predicted measurement (see the module docstring).

    Attributes:
        a_goal: ``(Da,)`` goal measurement (e.g. the encoder's mean of the goal image), or
            ``(T, Da)``, one per plan step (a :class:`MeasurementCost`'s expansion).
        weight: ``(Da, Da)`` symmetric PSD weight ``W`` of ``C_k z - a_g``, or ``(T, Da, Da)``.
        ridge: ``ρ >= 0`` on ``‖z - z_g‖²``; a small one keeps the QP strictly convex in the
            latent directions ``C_k`` does not see.
    """

    a_goal: np.ndarray
    weight: np.ndarray
    ridge: float = 1e-3


class MeasurementCost:
    """A nonlinear cost of the predicted measurements ``a_k = C_k z_{k+1}`` of a plan, for
    :meth:`LatentMPC.plan`: the line search compares ``value(a) + ρ Σ ‖z - z_g‖² + uᵀ R u``
    (the model's own cost of a plan), and each QP uses the quadratic :meth:`expand` returns
    at the plan it linearises around (Gauss-Newton, as iLQR does for a nonlinear cost).

    Subclasses set ``da`` (the measurement size) and ``ridge`` (``ρ >= 0``) and implement
    :meth:`value` and :meth:`expand`; :class:`lgssm_ppl.control.image_cost.ImageGoalCost` is one.
    """

    da: int
    ridge: float = 1e-3

    def value(self, a: np.ndarray) -> float:
        """The cost ``Σ_k c(a_k)`` of the measurements ``a (T, Da)`` of one plan."""
        raise NotImplementedError

    def values(self, a: np.ndarray) -> np.ndarray:
        """:meth:`value` of each of ``N`` plans' measurements ``a (N, T, Da)``, ``(N,)``
        (override it to do them at once)."""
        return np.array([self.value(ai) for ai in a])

    def step_values(self, a: np.ndarray) -> np.ndarray:
        """The per-step costs ``c(a_k)`` of ``N`` plans' measurements ``a (N, T, Da)``,
        ``(N, T)`` (override it to do them at once)."""
        a = np.asarray(a, dtype=np.float64)
        return np.array([[self.value(ai[k:k + 1]) for k in range(a.shape[1])] for ai in a])

    def expand(self, a: np.ndarray) -> MeasurementGoal:
        """A per-step quadratic ``(a_k - t_k)ᵀ W_k (a_k - t_k)`` of ``c`` around ``a (T, Da)``:
        ``MeasurementGoal(t (T, Da), W (T, Da, Da), ridge)``."""
        raise NotImplementedError


def _measurement_dim(measurement) -> int:
    """``Da`` of a :class:`MeasurementCost` or a checked :class:`MeasurementGoal`."""
    if isinstance(measurement, MeasurementCost):
        return int(measurement.da)
    return measurement.a_goal.shape[-1]


def _measurement_goal(goal, T: Optional[int] = None) -> MeasurementGoal:
    """``goal`` checked: finite ``a_goal`` ``(Da,)`` or ``(T, Da)``, symmetric PSD weights
    ``(Da, Da)`` or ``(T, Da, Da)``, ``ridge >= 0``."""
    if not isinstance(goal, MeasurementGoal):
        raise ValueError(f"measurement: expected a MeasurementGoal, got {type(goal).__name__}")
    a = np.asarray(goal.a_goal, dtype=np.float64)
    if a.ndim not in (1, 2) or (a.ndim == 2 and T is not None and a.shape[0] != T):
        raise ValueError(f"measurement.a_goal: got shape {a.shape}, expected (Da,) or "
                         f"({'T' if T is None else T}, Da), the goal measurement")
    a = _as_array(a, a.shape, "measurement.a_goal")
    da = a.shape[-1]
    w = np.asarray(goal.weight, dtype=np.float64)
    if w.ndim == 3:
        if w.shape[0] != (a.shape[0] if a.ndim == 2 else w.shape[0]) or \
                (T is not None and w.shape[0] != T):
            raise ValueError(f"measurement.weight: got shape {w.shape}, expected one ({da}, "
                             f"{da}) weight per plan step")
        w = _as_array(w, (w.shape[0], da, da), "measurement.weight")
        W = 0.5 * (w + np.swapaxes(w, 1, 2))
        scale = np.maximum(1.0, np.abs(w).max(axis=(1, 2)))
        if np.abs(w - W).max(initial=0.0) > 1e-10 * scale.max(initial=1.0) or \
                (np.linalg.eigvalsh(W)[:, 0] < -1e-12 * scale).any():
            raise ValueError("measurement.weight must be symmetric positive semidefinite "
                             "at every plan step")
    else:
        W = _weight(w, da, "measurement.weight", definite=False)
    ridge = float(goal.ridge)
    if not (np.isfinite(ridge) and ridge >= 0):
        raise ValueError(f"measurement.ridge: expected a finite number >= 0, got {goal.ridge!r}")
    return MeasurementGoal(a, W, ridge)


# --------------------------------------------------------------------------- input checking


def _as_array(x, shape: tuple, name: str, hint: str = "") -> np.ndarray:
    arr = np.asarray(x, dtype=np.float64)
    if arr.shape != shape:
        raise ValueError(
            f"{name} must have shape {shape}, got {arr.shape}{'; ' + hint if hint else ''}"
        )
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} contains NaN or inf; expected finite values")
    return arr


def _weight(value, d: int, name: str, definite: bool) -> np.ndarray:
    """``(d, d)`` symmetric weight from a scalar, a diagonal ``(d,)`` or a full ``(d, d)``."""
    w = np.asarray(value, dtype=np.float64)
    if w.ndim == 0:
        w = np.full(d, float(w))
    if w.shape == (d,):
        w = np.diag(w)
    if w.shape != (d, d):
        raise ValueError(f"{name} must be a scalar, ({d},) or ({d}, {d}), got shape {w.shape}")
    if not np.all(np.isfinite(w)) or not np.allclose(w, w.T, atol=1e-12, rtol=1e-10):
        raise ValueError(f"{name} must be a finite symmetric matrix")
    eig_min = np.linalg.eigvalsh(w)[0]
    scale = max(1.0, float(np.abs(w).max()))
    if (definite and eig_min <= 1e-12 * scale) or eig_min < -1e-12 * scale:
        kind = "positive definite" if definite else "positive semidefinite"
        raise ValueError(f"{name} must be {kind} (eq. 14); smallest eigenvalue {eig_min:.3g}")
    return 0.5 * (w + w.T)


def _psd_factor(w: np.ndarray) -> np.ndarray:
    """``L`` with ``Lᵀ L = w`` for a PSD ``w`` (eigen-decomposition: Cholesky fails on PSD)."""
    vals, vecs = np.linalg.eigh(w)
    return np.sqrt(np.clip(vals, 0.0, None))[:, None] * vecs.T


def _bounds(config: MPCConfig, m: int) -> tuple[np.ndarray, np.ndarray]:
    """``(Du,)`` lower and upper control bounds from scalars or ``(Du,)`` settings."""
    out = []
    for name in ("u_min", "u_max"):
        b = np.asarray(getattr(config, name), dtype=np.float64)
        if b.shape not in ((), (m,)):
            raise ValueError(f"{name} must be a scalar or ({m},), got shape {b.shape}")
        out.append(np.broadcast_to(b, (m,)).copy())
    lo, hi = out
    if np.any(np.isnan(lo)) or np.any(np.isnan(hi)) or np.any(lo > hi):
        raise ValueError(f"control bounds need u_min <= u_max, got u_min={lo}, u_max={hi}")
    return lo, hi


def _check_dynamics(A, B, T: int, n: int, m: int, source: str) -> tuple[np.ndarray, np.ndarray]:
    A = _as_array(A, (T, n, n), f"{source} A", "one (Dz, Dz) transition matrix per step")
    B = _as_array(B, (T, n, m), f"{source} B", "one (Dz, Du) control matrix per step")
    return A, B



# --------------------------------------------------------------------------- helpers


def compose_action_repeat(A: np.ndarray, B: np.ndarray, r: int) -> tuple[np.ndarray, np.ndarray]:
    """Dynamics of plan steps that each hold one control for ``r`` environment steps.

    For one group of steps ``A_0..A_{r-1}``, ``B_0..B_{r-1}`` with the control held,
    ``z_r = Ã z_0 + B̃ u`` with ``Ã = A_{r-1} ⋯ A_0`` and
    ``B̃ = A_{r-1} ⋯ A_1 B_0 + … + A_{r-1} B_{r-2} + B_{r-1}``.

    Args:
        A: ``(T * r, Dz, Dz)``; B: ``(T * r, Dz, Du)``; r: steps per plan step (>= 1).
    Returns:
        ``Ã (T, Dz, Dz)``, ``B̃ (T, Dz, Du)``.
    """
    if not isinstance(r, (int, np.integer)) or isinstance(r, bool) or r < 1:
        raise ValueError(f"action repeat r must be an integer >= 1, got {r!r}")
    A = np.asarray(A, dtype=np.float64)
    B = np.asarray(B, dtype=np.float64)
    if A.ndim != 3 or A.shape[1] != A.shape[2] or B.ndim != 3 or B.shape[:2] != A.shape[:2]:
        raise ValueError(
            f"expected A (T*r, Dz, Dz) and B (T*r, Dz, Du), got {A.shape} and {B.shape}"
        )
    if A.shape[0] % r:
        raise ValueError(f"the number of steps {A.shape[0]} is not a multiple of r={r}")
    T, n, m = A.shape[0] // r, A.shape[1], B.shape[2]
    A = A.reshape(T, r, n, n)
    B = B.reshape(T, r, n, m)
    At = np.broadcast_to(np.eye(n), (T, n, n)).copy()
    Bt = np.zeros((T, n, m))
    for j in range(r):
        # Ã ← A_j Ã,  B̃ ← A_j B̃ + B_j  (one more step with the same control)
        At = A[:, j] @ At
        Bt = A[:, j] @ Bt + B[:, j]
    return At, Bt



def _rollout(z0: np.ndarray, A: np.ndarray, B: np.ndarray, u: np.ndarray) -> np.ndarray:
    z = np.empty((A.shape[0] + 1, z0.shape[0]))
    z[0] = z0
    for k in range(A.shape[0]):
        # z_{k+1} = A_k z_k + B_k u_k  (eq. 14 constraint)
        z[k + 1] = A[k] @ z[k] + B[k] @ u[k]
    return z


def _cost(z: np.ndarray, u: np.ndarray, z_goal: np.ndarray, Q: np.ndarray, R: np.ndarray) -> float:
    # eq. 14: Σ_k (z_{k+1} - z_g)ᵀ Q (z_{k+1} - z_g) + u_kᵀ R u_k
    e = z[1:] - z_goal
    return float((e * (e @ Q)).sum() + (u * (u @ R)).sum())


def _problem_cost(prob: "_Problem", z: np.ndarray, u: np.ndarray) -> float:
    """The cost of ``u`` and its latents ``z (T+1, Dz)`` under ``prob``: eq. 14, or with a
    :class:`MeasurementGoal` ``Σ ‖C_k z_{k+1} - a_g‖²_W + ρ ‖z_{k+1} - z_g‖² + uᵀ R u``."""
    if prob.C is None:
        return _cost(z, u, prob.z_goal, prob.Q, prob.R)
    g = prob.measurement
    e = np.einsum("kij,kj->ki", prob.C, z[1:]) - g.a_goal
    d = z[1:] - prob.z_goal
    W = np.broadcast_to(g.weight, (e.shape[0],) + g.weight.shape[-2:])
    return float(np.einsum("ki,kij,kj->", e, W, e) + g.ridge * (d * d).sum()
                 + (u * (u @ prob.R)).sum())


def _step_weights(prob: "_Problem") -> tuple[np.ndarray, np.ndarray]:
    """Per-step ``Q_k (T, Dz, Dz)`` and goals ``z_{g,k} (T, Dz)`` whose quadratic
    ``Σ (z_{k+1} - z_{g,k})ᵀ Q_k (z_{k+1} - z_{g,k})`` is the problem's state cost up to a
    constant: ``Q`` and ``z_g`` repeated for eq. 14; ``C_kᵀ W C_k + ρ I`` and
    ``Q_k⁻¹ (C_kᵀ W a_g + ρ z_g)`` for a measurement goal."""
    T, n = prob.A.shape[0], prob.A.shape[1]
    if prob.C is None:
        return np.broadcast_to(prob.Q, (T, n, n)), np.broadcast_to(prob.z_goal, (T, n))
    g = prob.measurement
    CtW = np.swapaxes(prob.C, 1, 2) @ g.weight  # (T, Dz, Da)
    Qk = CtW @ prob.C + g.ridge * np.eye(n)
    a_goal = np.broadcast_to(g.a_goal, (T, g.a_goal.shape[-1]))
    rhs = (CtW @ a_goal[..., None])[..., 0] + g.ridge * prob.z_goal
    try:
        zg = np.linalg.solve(Qk, rhs[..., None])[..., 0]
    except np.linalg.LinAlgError:
        raise ValueError("the measurement cost is singular in the latent (C_k^T W C_k has a "
                         "null space): give MeasurementGoal a ridge > 0") from None
    return Qk, zg


class _Problem(NamedTuple):
    """Validated, resolved data of one eq.-14 instance."""

    z0: np.ndarray
    z_goal: np.ndarray
    A: np.ndarray
    B: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    C: np.ndarray | None = None  # (T, Da, Dz) per plan step, with a measurement goal
    measurement: MeasurementGoal | None = None

