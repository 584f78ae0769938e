"""Latent model predictive control: the QP of eq. 14 and its re-linearisation loop (section III-C).

Given the initial latent ``z_1 = z0``, the goal latent ``z_g`` and the locally linear dynamics
``A_{1:T}, B_{1:T}`` along a guessed plan, eq. 14 is the bounded QP

    u* = argmin_u  Σ_{k=1}^{T} (z_{k+1} - z_g)ᵀ Q (z_{k+1} - z_g) + u_kᵀ R u_k
         s.t.      z_{k+1} = A_k z_k + B_k u_k,   z_1 = z0,   u_min <= u_k <= u_max.

Eliminating the states ("condensing") leaves ``T * Du`` variables: stacking
``Z = (z_2, ..., z_{T+1})`` gives ``Z = Φ z0 + Γ U`` with ``Φ_k = A_k ⋯ A_1`` and the block
lower-triangular ``Γ_{kj} = A_k ⋯ A_{j+1} B_j`` (j <= k), so the cost is
``Uᵀ (Γᵀ Q̄ Γ + R̄) U + 2 (Φ z0 - Z_g)ᵀ Q̄ Γ U + const`` with block-diagonal ``Q̄, R̄``.

Two backends solve it behind :meth:`LatentMPC.solve`:

- ``"osqp"``: OSQP on the condensed QP, set up once; a re-solve only refreshes the values of the
  (dense, upper-triangular, fixed-pattern) ``P`` and of ``q`` and warm-starts from the last plan.
- ``"cvxpy"``: a cvxpy problem built once with the condensed prediction matrices as
  ``Parameter``\\ s (DPP, so re-solves skip canonicalisation), solved by OSQP through cvxpy.

:meth:`LatentMPC.plan` re-linearises the learned dynamics around the latest plan and re-solves
until the plan moves by less than ``tol`` or ``max_iters`` is hit, as the paper describes.

A cost on the model's *predicted measurement* instead of the latent (:class:`MeasurementGoal`):
``Σ_k ‖C_k z_{k+1} - a_g‖²_W + ρ ‖z_{k+1} - z_g‖² + u_kᵀ R u_k`` with ``C_k`` the learned
measurement matrix along the plan (``linearize`` then returns it too). For fixed ``C_k`` it is
eq. 14 with a per-step weight ``Q_k = C_kᵀ W C_k + ρ I`` and per-step goal
``z_{g,k} = Q_k⁻¹ (C_kᵀ W a_g + ρ z_g)`` (up to a constant), which is what the QP solves; the
cost the line search compares is the measurement cost itself.

Solver status is checked on every solve. "solved" is accepted; "solved inaccurate" is accepted,
logged as a warning and reported in ``QPSolution.status``; anything else (infeasible, iteration
or time limit, non-convex, solver error) raises :class:`MPCSolveError`. Controls are clipped to
the bounds only when they violate them by less than the solver tolerance; a larger violation
raises :class:`MPCSolveError` as well. A controller never receives a silent garbage control.

The reference solvers the tests and benchmarks compare against (an unbounded Riccati LQR, a
fresh cvxpy build per solve) are ``bench/mpc_reference.py``.
"""
from __future__ import annotations

import logging
import time
import warnings
from dataclasses import dataclass
from typing import Callable, NamedTuple, Optional, Sequence

import numpy as np
import scipy.sparse as sp

__all__ = [
    "MPCConfig",
    "MeasurementGoal",
    "MeasurementCost",
    "MPCSolveError",
    "OffsetEstimator",
    "QPSolution",
    "Plan",
    "LatentMPC",
    "compose_action_repeat",
]

_log = logging.getLogger(__name__)

_BACKENDS = ("osqp", "cvxpy")
# Multiple of the solver's primal tolerance within which a bound violation is rounding, not error.
_BOUND_SLACK = 10.0

Linearize = Callable[[np.ndarray, np.ndarray], "tuple[np.ndarray, ...]"]


class MPCSolveError(RuntimeError):
    """The QP solver did not return a usable solution (status other than solved / inaccurate)."""


def _freeze(value):
    """Nested tuples for array-valued settings, so the config stays hashable and comparable."""
    if np.ndim(value) == 0:
        return float(value)
    return tuple(_freeze(v) for v in np.asarray(value, dtype=float))


@dataclass(frozen=True)
class MPCConfig:
    """Settings of the latent MPC (eq. 14). Defaults follow paper/reference-settings.md.

    Attributes:
        horizon: number of plan steps ``T`` (decision variables ``u_1..u_T``).
        Q_mpc: state weight: a scalar (``q I``), a diagonal ``(Dz,)`` or a PSD matrix ``(Dz, Dz)``.
        R_mpc: control weight: a scalar, ``(Du,)`` or a positive definite ``(Du, Du)``.
        u_min, u_max: control bounds, scalars or ``(Du,)``; ``±inf`` leaves a side unbounded.
        max_iters: cap on re-linearise-and-solve rounds in :meth:`LatentMPC.plan`.
        tol: the plan has converged when ``max |u_new - u_old| < tol``.
        damping: step factor of the re-linearisation. Each round moves the plan towards the
            QP's solution by a step ``beta`` (1 at first), multiplied by ``damping`` whenever the
            proposed change fails to shrink from one round to the next. Controls that move the
            model's own ``A_k, B_k`` (a GRU fed with ``u``) can otherwise make successive
            solutions jump between opposite bounds forever. ``1`` disables it.
        backend: ``"osqp"`` (direct, condensed) or ``"cvxpy"`` (Parameters, OSQP through cvxpy).
        action_repeat: environment steps one plan step is held for (the released controller uses
            3 plan steps of 3 environment steps); :meth:`LatentMPC.plan` asks ``linearize`` for
            ``horizon * action_repeat`` per-step matrices and composes them
            (:func:`compose_action_repeat`).
        eps_abs, eps_rel: OSQP absolute / relative tolerances (both backends). At 1e-7 the
            condensed problem reaches ~1e-9 in ``u`` in the same time as looser settings.
        polish: OSQP solution polishing (an exact solve on the identified active set). Off by
            default: the tolerances above are already accurate, and OSQP 1.x prints a line on
            stdout, whatever ``verbose`` says, whenever it finds no active bound to polish on.
        solver_max_iter: OSQP's own iteration cap for one QP.
        line_search: re-linearise to convergence on the model's own eq.-14 cost instead of
            the damped fixed-point iteration: each round's QP solution ``v`` gives a direction
            ``v - u``; the step ``u + beta (v - u)`` with the largest ``beta`` in 1, 1/2, ...,
            ``1/2^ls_steps`` that lowers the cost of the model's rollout under it (one
            ``linearize`` call per trial) is taken. The plan has converged when the step is below
            ``tol``, the cost falls by less than ``cost_rtol`` (relative), or no trial step lowers
            it (a stationary plan of the model's cost); ``max_iters`` is only a safety cap.
        initial_plans: plans the search starts from, the cheapest (by the model's cost) kept:
            the warm start (the previous plan shifted), then zero control, full control at either
            bound, and bang-bang switches between the bounds at mid-horizon (up to 6). With
            ``line_search`` only; 1 is the warm start alone.
        switch_periods: more initial plans (``line_search``): bang-bang between the bounds,
            switching every ``P // 2`` plan steps, at 4 phases, for each period ``P`` (plan
            steps). A system that must be pumped (a pendulum swinging up under a weak torque)
            gains from no plan a local search reaches from the six above; the cheapest by the
            model's cost is kept, as for the others.
        score_stride: rank the initial plans of a :class:`MeasurementCost` on every
            ``score_stride``-th plan step only (its cost times ``score_stride``; the kept plan's
            cost is then taken in full; with ``linearize_batch``): fewer frames to decode for
            many candidates.
        ls_steps: halvings of ``beta`` tried per round (``line_search``).
        cost_rtol: relative cost decrease below which a ``line_search`` plan has converged.
    """

    horizon: int = 9
    Q_mpc: float | Sequence = 1.0
    R_mpc: float | Sequence = 1.0
    u_min: float | Sequence = -np.inf
    u_max: float | Sequence = np.inf
    max_iters: int = 10
    tol: float = 1e-4
    damping: float = 0.5
    backend: str = "osqp"
    action_repeat: int = 1
    eps_abs: float = 1e-7
    eps_rel: float = 1e-7
    polish: bool = False
    solver_max_iter: int = 4000
    line_search: bool = False
    initial_plans: int = 1
    switch_periods: tuple = ()
    score_stride: int = 1
    ls_steps: int = 5
    cost_rtol: float = 1e-6

    def __post_init__(self):
        for name in ("Q_mpc", "R_mpc", "u_min", "u_max"):
            object.__setattr__(self, name, _freeze(getattr(self, name)))
        for name in ("horizon", "max_iters", "action_repeat", "solver_max_iter", "ls_steps",
                     "score_stride"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 1:
                raise ValueError(f"MPCConfig.{name} must be an integer >= 1, got {value!r}")
        periods = tuple(self.switch_periods)
        if not all(isinstance(p, (int, np.integer)) and not isinstance(p, bool) and p >= 2
                   for p in periods):
            raise ValueError(f"MPCConfig.switch_periods must be integers >= 2 (plan steps), got "
                             f"{self.switch_periods!r}")
        object.__setattr__(self, "switch_periods", tuple(int(p) for p in periods))
        if not isinstance(self.initial_plans, (int, np.integer)) or not 1 <= self.initial_plans <= 6:
            raise ValueError(f"MPCConfig.initial_plans must be an integer in [1, 6], got "
                             f"{self.initial_plans!r}")
        for name in ("tol", "eps_abs", "eps_rel", "cost_rtol"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise ValueError(f"MPCConfig.{name} must be a positive number, got {value!r}")
        if self.backend not in _BACKENDS:
            raise ValueError(
                f"MPCConfig.backend must be one of {_BACKENDS}, got {self.backend!r}"
            )
        if not 0.0 < self.damping <= 1.0:
            raise ValueError(f"MPCConfig.damping must be in (0, 1], got {self.damping!r}")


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
    :meth:`value` and :meth:`expand`; :class:`lgssm_ppl.image_cost.ImageGoalCost` is one.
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


class QPSolution(NamedTuple):
    """One solve of eq. 14.

    Attributes:
        u: ``(T, Du)`` optimal controls, within the bounds.
        z: ``(T+1, Dz)`` latents predicted by the linear model the QP used, ``z[0] = z0``.
        cost: value of eq. 14 at ``u`` (with the constant term, so comparable across backends).
        status: ``"solved"`` or ``"solved_inaccurate"`` (the latter is logged as a warning).
        solve_time_s: wall time of the whole solve (condensing, solver, checks).
        solver_iters: iterations the QP solver took.
        solver: the solver that produced it (``"OSQP"``, ``"cvxpy/OSQP"``, ``"CLARABEL"``, ...).
    """

    u: np.ndarray
    z: np.ndarray
    cost: float
    status: str
    solve_time_s: float
    solver_iters: int
    solver: str


class Plan(NamedTuple):
    """The outcome of :meth:`LatentMPC.plan`: the final QP solution and how it was reached.

    Attributes:
        u: ``(T, Du)`` planned controls; ``u[0]`` is applied (for ``action_repeat`` env steps).
        z: ``(T+1, Dz)`` predicted latents at plan-step resolution, ``z[0] = z0``.
        cost: eq. 14 at ``u`` under the last linearisation.
        converged: the plan settled (``reason`` other than ``"max_iters"``).
        iterations: number of QP solves.
        reason: ``"converged"`` (``max |Δu| < tol``, or with ``line_search`` a relative cost
            decrease below ``cost_rtol``), ``"stationary"`` (``line_search``: no trial step
            lowered the model's cost) or ``"max_iters"``.
        delta_u: ``max |Δu|`` after each solve (against the plan it was linearised around).
        statuses: solver status of each solve.
        solve_times_s: wall time of each solve.
        solver_iters: QP-solver iterations of each solve.
        linearize_time_s: total time spent in ``linearize`` (the model).
        total_time_s: wall time of the whole call.
    """

    u: np.ndarray
    z: np.ndarray
    cost: float
    converged: bool
    iterations: int
    reason: str
    delta_u: tuple
    statuses: tuple
    solve_times_s: tuple
    solver_iters: tuple
    linearize_time_s: float
    total_time_s: float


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


def _rollout(z0: np.ndarray, A: np.ndarray, B: np.ndarray, u: np.ndarray,
             offset: np.ndarray | None = None) -> np.ndarray:
    z = np.empty((A.shape[0] + 1, z0.shape[0]))
    z[0] = z0
    for k in range(A.shape[0]):
        # z_{k+1} = A_k z_k + B_k u_k (+ c_k)  (eq. 14 constraint)
        z[k + 1] = A[k] @ z[k] + B[k] @ u[k]
        if offset is not None:
            z[k + 1] += offset[k]
    return z


def compose_offset(A: np.ndarray, c: np.ndarray, r: int) -> np.ndarray:
    """Per-plan-step offsets of a constant per-step offset ``c (Dz,)`` under action repeat:
    ``c̃ = A_{r-1} ⋯ A_1 c + … + A_{r-1} c + c`` for each group of ``r`` steps of ``A (T*r, Dz,
    Dz)``; returns ``(T, Dz)`` (``c`` repeated when ``r = 1``)."""
    A = np.asarray(A, dtype=np.float64)
    T, n = A.shape[0] // r, A.shape[1]
    out = np.zeros((T, n))
    for i in range(T):
        for j in range(r):
            out[i] = A[i * r + j] @ out[i] + c
    return out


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
    offset: np.ndarray | None = None  # (T, Dz) added to each step, or None
    C: np.ndarray | None = None  # (T, Da, Dz) per plan step, with a measurement goal
    measurement: MeasurementGoal | None = None


def _finish(prob: _Problem, u: np.ndarray, predict: Callable[[np.ndarray], np.ndarray],
            status: str, iters: int, solver: str, t0: float, tol: float) -> QPSolution:
    """Bound check (violations beyond ``tol`` are errors, not clipped), prediction and cost.

    ``predict(u (T, Du)) -> z (T+1, Dz)`` gives the latents of eq. 14's linear model.
    """
    violation = max(float((prob.lo - u).max()), float((u - prob.hi).max()), 0.0)
    if violation > tol:
        raise MPCSolveError(
            f"solver returned controls violating the bounds by {violation:.3g} "
            f"(allowed {tol:.3g}, status {status!r})"
        )
    u = np.clip(u, prob.lo, prob.hi)
    if status != "solved":
        _log.warning("MPC QP status %r: solution accepted with reduced accuracy", status)
    z = predict(u)
    return QPSolution(u, z, _problem_cost(prob, z, u), status,
                      time.perf_counter() - t0, int(iters), solver)


def _bound_tol(config: MPCConfig, lo: np.ndarray, hi: np.ndarray) -> float:
    finite = np.abs(np.concatenate([lo, hi]))
    scale = max(1.0, float(finite[np.isfinite(finite)].max(initial=0.0)))
    # OSQP's primal criterion is ||Ax - z|| <= eps_abs + eps_rel * max(||Ax||, ||z||).
    return _BOUND_SLACK * (config.eps_abs + config.eps_rel * scale)


def _offset(offset, T: int, n: int) -> np.ndarray | None:
    """``offset`` as ``(T, Dz)`` float64 (a ``(Dz,)`` one repeated), or None; checks it."""
    if offset is None:
        return None
    c = np.asarray(offset, dtype=np.float64)
    if c.shape == (n,):
        c = np.broadcast_to(c, (T, n))
    if c.shape != (T, n) or not np.all(np.isfinite(c)):
        raise ValueError(f"offset: got shape {c.shape}, expected finite ({n},) or ({T}, {n}): "
                         "a latent offset added to every step's dynamics")
    return c


class OffsetEstimator:
    """The disturbance estimate of offset-free MPC (Muske & Badgwell 2002; Pannocchia &
    Rawlings 2003), in latent space.

    A learned model can predict motion where the system has none (the UR10 model predicts a
    drift at rest). The controller then holds the *predicted* latent at the goal by steering
    the real system away from it, and settles at an offset. The filter's correction of each
    one-step prediction, ``e_k = m_{k|k} - m_{k|k-1}``, measures that error: at a standstill
    under a drift ``δ`` it is exactly ``-δ``. Its running average ``d`` is added to every step
    of the MPC's model (:meth:`LatentMPC.plan`'s ``offset``), which then predicts no drift::

        d <- d + gain * w_k * (e_k - d),    w_k = min(1, alpha_k)

    Weighting by ``alpha`` keeps a corrupted frame, whose update the filter already
    discounts, from pulling ``d`` towards 0.

    Args:
        n: latent dimension; gain: the averaging weight in (0, 1] (1: the last correction).
    """

    def __init__(self, n: int, gain: float):
        if not 0.0 < gain <= 1.0:
            raise ValueError(f"offset-free gain must be in (0, 1], got {gain!r}")
        self.n, self.gain = int(n), float(gain)
        self.d = np.zeros(self.n)

    def reset(self) -> None:
        """Forget the estimate (start of a new episode)."""
        self.d = np.zeros(self.n)

    def update(self, innovation, weight: float = 1.0) -> np.ndarray:
        """Fold in one correction ``m_{k|k} - m_{k|k-1}`` ``(Dz,)`` with its frame's ``alpha``;
        returns the new estimate ``d (Dz,)``."""
        e = _as_array(innovation, (self.n,), "innovation", "m_{k|k} - m_{k|k-1} (Dz,)")
        w = min(1.0, max(0.0, float(weight)))
        self.d = self.d + self.gain * w * (e - self.d)
        return self.d


def _cvxpy_status(problem) -> str:
    import cvxpy as cp

    if problem.status == cp.OPTIMAL:
        return "solved"
    if problem.status == cp.OPTIMAL_INACCURATE:
        return "solved_inaccurate"
    raise MPCSolveError(f"cvxpy ({problem.solver_stats.solver_name}) status {problem.status!r}")


# --------------------------------------------------------------------------- the controller


class LatentMPC:
    """Receding-horizon controller in latent space (eq. 14), one QP structure set up once.

    Args:
        n: latent dimension ``Dz``; m: control dimension ``Du``; config: :class:`MPCConfig`.

    ``solve`` handles one QP for given dynamics; ``plan`` re-linearises the model around the plan
    until it settles and remembers the result, so that the next ``plan`` call (the next control
    step) starts from it shifted by one step. Call :meth:`reset` between episodes.
    """

    def __init__(self, n: int, m: int, config: MPCConfig | None = None):
        for name, value in (("n", n), ("m", m)):
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        self.n, self.m = int(n), int(m)
        self.config = config = MPCConfig() if config is None else config
        if not isinstance(config, MPCConfig):
            raise ValueError(f"config must be an MPCConfig, got {type(config).__name__}")
        self.Q = _weight(config.Q_mpc, n, "Q_mpc", definite=False)
        self.R = _weight(config.R_mpc, m, "R_mpc", definite=True)
        self.lo, self.hi = _bounds(config, m)
        self._bound_tol = _bound_tol(config, self.lo, self.hi)
        T = config.horizon
        self._nu = T * m
        self._lo_bar = np.tile(self.lo, T)
        self._hi_bar = np.tile(self.hi, T)
        # Preallocated condensing buffer [Φ z0 | Γ] as (T, Dz, 1 + T*Du): column 0 is the free
        # response, then Γ's blocks; the columns right of step k's block are never written, so
        # they stay zero across solves.
        self._M = np.zeros((T, n, 1 + self._nu))
        self._Rbar = np.kron(np.eye(T), self.R)
        self._last_u: np.ndarray | None = None
        if config.backend == "osqp":
            self._setup_osqp()
        else:
            self._setup_cvxpy()

    # ------------------------------------------------------------------ backends

    def _setup_osqp(self):
        import osqp

        if int(osqp.__version__.split(".")[0]) < 1:
            raise ImportError(f"the osqp backend needs osqp >= 1.0, found {osqp.__version__}")
        nu = self._nu
        # P is dense: fix its upper-triangular CSC pattern once (explicit entries, even zeros).
        cols = np.repeat(np.arange(nu), np.arange(1, nu + 1))
        rows = np.concatenate([np.arange(j + 1) for j in range(nu)])
        indptr = np.concatenate([[0], np.cumsum(np.arange(1, nu + 1))])
        self._P_rows, self._P_cols = rows, cols
        P0 = sp.csc_matrix((self._Rbar[rows, cols], rows, indptr), shape=(nu, nu))
        self._solver = osqp.OSQP()
        self._solver.setup(
            P0, np.zeros(nu), sp.identity(nu, format="csc"), self._lo_bar, self._hi_bar,
            eps_abs=self.config.eps_abs, eps_rel=self.config.eps_rel,
            polishing=self.config.polish, max_iter=self.config.solver_max_iter,
            warm_starting=True, verbose=False,
        )
        self._osqp_status = {
            osqp.SolverStatus.OSQP_SOLVED: "solved",
            osqp.SolverStatus.OSQP_SOLVED_INACCURATE: "solved_inaccurate",
        }

    def _setup_cvxpy(self):
        import cvxpy as cp

        T, n, nu = self.config.horizon, self.n, self._nu
        self._U = cp.Variable(nu)
        # Q̄^{1/2} Γ and Q̄^{1/2} (Φ z0 - Z_g) as Parameters: objective and constraints are then
        # DPP, so cvxpy canonicalises once and a re-solve only maps new parameter values.
        self._G = cp.Parameter((T * n, nu))
        self._h = cp.Parameter(T * n)
        self._Lq = _psd_factor(self.Q)
        Lr_bar = np.kron(np.eye(T), np.linalg.cholesky(self.R).T)
        objective = cp.sum_squares(self._G @ self._U + self._h) + cp.sum_squares(Lr_bar @ self._U)
        constraints = []
        lo_idx = np.flatnonzero(np.isfinite(self._lo_bar))
        hi_idx = np.flatnonzero(np.isfinite(self._hi_bar))
        if lo_idx.size:
            constraints.append(self._U[lo_idx] >= self._lo_bar[lo_idx])
        if hi_idx.size:
            constraints.append(self._U[hi_idx] <= self._hi_bar[hi_idx])
        self.cvxpy_problem = cp.Problem(cp.Minimize(objective), constraints)

    # ------------------------------------------------------------------ condensing

    def _condense(self, z0: np.ndarray, A: np.ndarray, B: np.ndarray,
                  offset: np.ndarray | None = None) -> np.ndarray:
        """Fill ``M = [Φ z0 | Γ]`` ``(T, Dz, 1 + T*Du)`` in place (one matmul per step); with
        an ``offset (T, Dz)`` the first column is the free response ``z_{k+1} = A_k z_k + c_k``."""
        m, M = self.m, self._M
        M[0, :, 0] = A[0] @ z0
        M[0, :, 1:1 + m] = B[0]
        if offset is not None:
            M[0, :, 0] += offset[0]
        for k in range(1, A.shape[0]):
            # (Φ z0)_k = A_k (Φ z0)_{k-1};  Γ_{kj} = A_k Γ_{k-1,j} (j < k);  Γ_{kk} = B_k
            # (full width: the columns right of block k-1 are zero, so stay zero)
            np.matmul(A[k], M[k - 1], out=M[k])
            M[k, :, 1 + k * m:1 + (k + 1) * m] = B[k]
            if offset is not None:
                M[k, :, 0] += offset[k]
        return M

    def _predict(self, z0: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``z (T+1, Dz)`` from the condensed model ``Z = Φ z0 + Γ U`` of the last condensing."""
        z = np.empty((self.config.horizon + 1, self.n))
        z[0] = z0
        z[1:] = self._M[:, :, 0] + self._M[:, :, 1:] @ u.reshape(self._nu)
        return z

    # ------------------------------------------------------------------ public

    def _problem(self, z0, z_goal, A, B, source: str, offset=None, C=None,
                 measurement=None) -> _Problem:
        T, n, m = self.config.horizon, self.n, self.m
        A, B = _check_dynamics(A, B, T, n, m, source)
        z0 = _as_array(z0, (n,), "z0", "the initial latent (Dz,)")
        zg = _as_array(z_goal, (n,), "z_goal", "the goal latent (Dz,)")
        if (C is None) != (measurement is None):
            raise ValueError("a measurement cost needs both C (T, Da, Dz) and a MeasurementGoal")
        if measurement is not None:
            measurement = _measurement_goal(measurement, T)
            da = measurement.a_goal.shape[-1]
            C = _as_array(C, (T, da, n), f"{source} C", "one (Da, Dz) measurement matrix per step")
        return _Problem(z0, zg, A, B, self.Q, self.R, self.lo, self.hi, _offset(offset, T, n),
                        C, measurement)

    def solve(self, z0, z_goal, A, B, warm_u=None, offset=None, C=None,
              measurement: Optional[MeasurementGoal] = None) -> QPSolution:
        """Solve eq. 14 once for the given dynamics.

        Args:
            z0: ``(Dz,)`` initial latent ``z_1``; z_goal: ``(Dz,)``.
            A: ``(T, Dz, Dz)``, B: ``(T, Dz, Du)`` with ``T = config.horizon`` (plan steps).
            warm_u: ``(T, Du)`` initial guess for the solver (the osqp backend warm-starts from
                it; the cvxpy backend always warm-starts from its previous solution).
            offset: ``(T, Dz)`` or ``(Dz,)`` latent offsets ``c_k`` of affine dynamics
                ``z_{k+1} = A_k z_k + B_k u_k + c_k`` (an estimated disturbance, see
                :class:`OffsetEstimator`), or None.
            C, measurement: ``(T, Da, Dz)`` measurement matrices of ``z_2..z_{T+1}`` and a
                :class:`MeasurementGoal`: the cost on the predicted measurement ``C_k z_{k+1}``
                instead of eq. 14's latent cost (``z_goal`` then only anchors the ridge).
        Returns:
            :class:`QPSolution`. Raises :class:`MPCSolveError` when the solver fails.
        """
        t0 = time.perf_counter()
        prob = self._problem(z0, z_goal, A, B, "solve():", offset, C, measurement)
        if warm_u is not None:
            warm_u = _as_array(warm_u, (self.config.horizon, self.m), "warm_u")
        return self._solve(prob, warm_u, t0)

    def _solve(self, prob: _Problem, warm_u: np.ndarray | None, t0: float) -> QPSolution:
        """:meth:`solve` on validated inputs; ``t0`` is when the caller's clock started."""
        M = self._condense(prob.z0, prob.A, prob.B, prob.offset)
        Gam = M[:, :, 1:]
        T, n, nu = self.config.horizon, self.n, self._nu
        # per-step weights and goals (eq. 14's Q and z_g repeated, unless a measurement cost)
        Qk, zgk = (self.Q, prob.z_goal) if prob.C is None else _step_weights(prob)
        c = M[:, :, 0] - zgk  # (T, Dz): Φ z0 - Z_g
        if self.config.backend == "osqp":
            QG = np.matmul(Qk, Gam).reshape(T * n, nu)
            G = Gam.reshape(T * n, nu)
            # condensed eq. 14 (halved, as OSQP minimises ½ xᵀPx + qᵀx):
            # P = Γᵀ Q̄ Γ + R̄,  q = Γᵀ Q̄ (Φ z0 - Z_g)
            P = G.T @ QG + self._Rbar
            q = QG.T @ c.reshape(T * n)
            self._solver.update(Px=P[self._P_rows, self._P_cols], q=q)
            if warm_u is not None:
                self._solver.warm_start(x=warm_u.reshape(nu))
            res = self._solver.solve(raise_error=False)
            status = self._osqp_status.get(res.info.status_val)
            if status is None:
                raise MPCSolveError(
                    f"OSQP status {res.info.status!r} after {res.info.iter} iterations"
                )
            u, iters, solver = res.x, res.info.iter, "OSQP"
        else:
            import cvxpy as cp

            # G = Q̄^{1/2} Γ, h = Q̄^{1/2} (Φ z0 - Z_g), so ||G U + h||² = (Z - Z_g)ᵀ Q̄ (Z - Z_g)
            Lq = self._Lq if prob.C is None else np.stack([_psd_factor(q) for q in Qk])
            self._G.value = np.matmul(Lq, Gam).reshape(T * n, nu)
            h = c @ Lq.T if Lq.ndim == 2 else np.einsum("kij,kj->ki", Lq, c)
            self._h.value = h.reshape(T * n)
            with warnings.catch_warnings():
                # the status is checked (and an inaccurate solve logged) right below
                warnings.filterwarnings("ignore", "Solution may be inaccurate", UserWarning)
                self.cvxpy_problem.solve(
                    solver=cp.OSQP, warm_start=True, eps_abs=self.config.eps_abs,
                    eps_rel=self.config.eps_rel, polishing=self.config.polish,
                    max_iter=self.config.solver_max_iter,
                )
            status = _cvxpy_status(self.cvxpy_problem)
            u, iters = self._U.value, self.cvxpy_problem.solver_stats.num_iters or 0
            solver = "cvxpy/" + self.cvxpy_problem.solver_stats.solver_name
        u = np.asarray(u).reshape(T, self.m)
        return _finish(prob, u, lambda u_: self._predict(prob.z0, u_), status, iters, solver,
                       t0, self._bound_tol)

    def reset(self) -> None:
        """Forget the previous plan (start of a new episode)."""
        self._last_u = None

    def plan(self, z0, z_goal, linearize: Linearize, u_init=None, offset=None,
             measurement: "MeasurementGoal | MeasurementCost | None" = None,
             linearize_batch: Optional[Callable] = None) -> Plan:
        """Re-linearise and re-solve eq. 14 until the plan settles (section III-C).

        Round i: ``A, B = linearize(z0, u_i)``; ``v = solve(z0, z_goal, A, B, warm_u=u_i)``;
        ``u_{i+1} = u_i + beta (v - u_i)``, where ``beta`` starts at 1 and is multiplied by
        ``config.damping`` whenever ``max |v - u_i|`` does not shrink; stop when
        ``max |v - u_i| < tol`` ("converged": ``u`` is then a fixed point of
        linearise-and-solve) or after ``max_iters`` rounds ("max_iters"; the last iterate is
        returned).

        Args:
            z0, z_goal: ``(Dz,)``.
            linearize: ``(z0 (Dz,), u (T*r, Du)) -> (A (T*r, Dz, Dz), B (T*r, Dz, Du))``, the
                model's matrices along the controls (``r = action_repeat``; the plan's controls
                are passed repeated ``r`` times and the matrices composed per plan step).
            u_init: ``(T, Du)`` first guess (clipped to the bounds); default: the previous plan
                shifted by one step (its last control repeated), or zeros after :meth:`reset`.
            offset: ``(Dz,)`` constant latent offset added to every environment step of the
                model (offset-free MPC: the negative of the drift the model predicts and the
                system does not show, from :class:`OffsetEstimator`), or None.
            measurement: a :class:`MeasurementGoal` or a :class:`MeasurementCost`: plan on
                the predicted measurement ``C_k z_{k+1}`` (see the module docstring);
                ``linearize`` must then return ``(A, B, C)`` with ``C (T*r, Da, Dz)`` (step
                ``k``'s matrix of ``z_{k+1}``).
            linearize_batch: ``linearize`` for ``N`` plans at once, ``(z0, u (N, T*r, Du)) ->``
                the same matrices with a leading ``N``: the ``line_search``'s initial plans are
                then scored in one call (and a :class:`MeasurementCost` in one ``values``).
        Returns:
            :class:`Plan`.
        """
        t0 = time.perf_counter()
        cfg = self.config
        T, m = cfg.horizon, self.m
        z0 = _as_array(z0, (self.n,), "z0", "the initial latent (Dz,)")
        z_goal = _as_array(z_goal, (self.n,), "z_goal", "the goal latent (Dz,)")
        if offset is not None:
            offset = _as_array(offset, (self.n,), "offset", "a latent offset (Dz,)")
        if isinstance(measurement, MeasurementCost):
            da, ridge = getattr(measurement, "da", None), getattr(measurement, "ridge", None)
            if not (isinstance(da, (int, np.integer)) and da >= 1 and ridge is not None
                    and np.isfinite(ridge) and ridge >= 0):
                raise ValueError(f"measurement: a MeasurementCost needs an integer da >= 1 and a "
                                 f"ridge >= 0, got da={da!r}, ridge={ridge!r}")
        elif measurement is not None:
            measurement = _measurement_goal(measurement, T)
        if u_init is not None:
            u = _as_array(u_init, (T, m), "u_init")
        elif self._last_u is not None:
            u = np.concatenate([self._last_u[1:], self._last_u[-1:]])
        else:
            u = np.zeros((T, m))
        u = np.clip(u, self.lo, self.hi)
        if cfg.line_search:
            return self._plan_line_search(z0, z_goal, linearize, u, offset, t0, measurement,
                                          linearize_batch)
        deltas, statuses, times, iters = [], [], [], []
        lin_time = 0.0
        converged = False
        beta = 1.0
        for _ in range(cfg.max_iters):
            A, B, off, C, seconds = self._matrices(z0, u, linearize, offset, measurement)
            lin_time += seconds
            t_solve = time.perf_counter()
            prob = self._qp_problem(z0, z_goal, u, (A, B, off, C), measurement)
            sol = self._solve(prob, u, t_solve)
            delta = float(np.max(np.abs(sol.u - u)))
            if deltas and delta >= deltas[-1]:
                beta *= cfg.damping
            statuses.append(sol.status)
            times.append(sol.solve_time_s)
            iters.append(sol.solver_iters)
            if delta < cfg.tol or beta == 1.0:
                u, z = sol.u, sol.z
            else:
                # a convex combination of two points in the box stays in the box
                u = u + beta * (sol.u - u)
                z = _rollout(z0, A, B, u, off)
            cost = self._plan_cost(z0, z_goal, u, z, (A, B, off, C), measurement)
            deltas.append(delta)
            if delta < cfg.tol:
                converged = True
                break
        self._last_u = u
        return Plan(
            u=u, z=z, cost=cost, converged=converged, iterations=len(deltas),
            reason="converged" if converged else "max_iters", delta_u=tuple(deltas),
            statuses=tuple(statuses), solve_times_s=tuple(times), solver_iters=tuple(iters),
            linearize_time_s=lin_time, total_time_s=time.perf_counter() - t0,
        )

    def _matrices(self, z0, u, linearize: Linearize, offset, measurement=None):
        """The plan-step ``A, B`` (and offsets, and with a ``measurement`` goal the ``C`` of
        each plan step's last environment step) of ``linearize`` along the plan ``u``, checked
        and composed over the action repeat, and the seconds ``linearize`` took."""
        T, r = self.config.horizon, self.config.action_repeat
        t = time.perf_counter()
        out = linearize(z0.copy(), np.repeat(u, r, axis=0))
        seconds = time.perf_counter() - t
        want = 2 if measurement is None else 3
        da = None if measurement is None else _measurement_dim(measurement)
        if not isinstance(out, (tuple, list)) or len(out) != want:
            raise ValueError(f"linearize() must return {'(A, B)' if want == 2 else '(A, B, C)'}"
                             + ("" if want == 2 else " for a measurement cost") + f", got "
                             f"{len(out) if isinstance(out, (tuple, list)) else type(out).__name__}"
                             + (" values" if isinstance(out, (tuple, list)) else ""))
        A, B = _check_dynamics(out[0], out[1], T * r, self.n, self.m, "linearize() returned")
        C = None
        if measurement is not None:
            C = _as_array(out[2], (T * r, da, self.n), "linearize() returned C",
                          "one (Da, Dz) measurement matrix per step")[r - 1::r]
        off = None if offset is None else compose_offset(A, offset, r)
        if r > 1:
            A, B = compose_action_repeat(A, B, r)
        return A, B, off, C, seconds

    def _qp_problem(self, z0, z_goal, u, lin, measurement, z=None) -> _Problem:
        """The QP of one round around the plan ``u`` with matrices ``lin = (A, B, off, C)``: a
        :class:`MeasurementCost` is expanded at the plan's predicted measurements."""
        A, B, off, C = lin
        if isinstance(measurement, MeasurementCost):
            z = _rollout(z0, A, B, u, off) if z is None else z
            measurement = _measurement_goal(
                measurement.expand(np.einsum("kij,kj->ki", C, z[1:])), A.shape[0])
        return _Problem(z0, z_goal, A, B, self.Q, self.R, self.lo, self.hi, off, C, measurement)

    def _plan_cost(self, z0, z_goal, u, z, lin, measurement) -> float:
        """The model's cost of the plan ``u`` with latents ``z``: eq. 14, the fixed measurement
        goal's, or a :class:`MeasurementCost`'s ``value`` plus its ridge and ``uᵀ R u``."""
        if isinstance(measurement, MeasurementCost):
            a = np.einsum("kij,kj->ki", lin[3], z[1:])
            d = z[1:] - z_goal
            return float(measurement.value(a)) + measurement.ridge * float((d * d).sum()) \
                + float((u * (u @ self.R)).sum())
        A, B, off, C = lin
        return _problem_cost(_Problem(z0, z_goal, A, B, self.Q, self.R, self.lo, self.hi, off,
                                      C, measurement), z, u)

    def _initial_plans(self, u_warm: np.ndarray) -> list[np.ndarray]:
        """The candidates of ``config.initial_plans``: warm start, zero, either bound, and the
        two bang-bang switches at mid-horizon (bounds clipped to finite values)."""
        T = self.config.horizon
        lo = np.where(np.isfinite(self.lo), self.lo, -1.0)
        hi = np.where(np.isfinite(self.hi), self.hi, 1.0)
        half = np.arange(T)[:, None] < (T + 1) // 2
        plans = [u_warm, np.zeros_like(u_warm), np.broadcast_to(hi, u_warm.shape),
                 np.broadcast_to(lo, u_warm.shape), np.where(half, hi, lo), np.where(half, lo, hi)]
        plans = plans[:self.config.initial_plans]
        t = np.arange(T)[:, None]
        for P in self.config.switch_periods:
            half_period = P // 2
            for phase in range(0, P, max(1, P // 4)):
                plans.append(np.where(((t + phase) // half_period) % 2 == 0, hi, lo)
                             * np.ones_like(u_warm))
        return [np.clip(p, self.lo, self.hi).astype(np.float64) for p in plans]

    def _score_batch(self, z0, z_goal, plans, linearize_batch, offset, measurement):
        """``[(u, cost, z, lin), ...]`` of the candidate ``plans`` with one ``linearize_batch``
        call, one vectorised rollout and (a :class:`MeasurementCost`) one ``values`` call."""
        T, r, n = self.config.horizon, self.config.action_repeat, self.n
        U = np.stack(plans)
        N = len(plans)
        out = linearize_batch(z0.copy(), np.repeat(U, r, axis=1))
        want = 2 if measurement is None else 3
        if not isinstance(out, (tuple, list)) or len(out) != want:
            raise ValueError(f"linearize_batch() must return {want} arrays with a leading "
                             f"batch of {N}")
        A = _as_array(out[0], (N, T * r, n, n), "linearize_batch() returned A")
        B = _as_array(out[1], (N, T * r, n, self.m), "linearize_batch() returned B")
        C = None
        if measurement is not None:
            C = _as_array(out[2], (N, T * r, _measurement_dim(measurement), n),
                          "linearize_batch() returned C")[:, r - 1::r]
        lins = []
        for i in range(N):
            off = None if offset is None else compose_offset(A[i], offset, r)
            Ai, Bi = compose_action_repeat(A[i], B[i], r) if r > 1 else (A[i], B[i])
            lins.append((Ai, Bi, off, None if C is None else C[i]))
        # all candidates' rollouts at once: z_{k+1} = A_k z_k + B_k u_k (+ c_k)
        As, Bs = np.stack([lin[0] for lin in lins]), np.stack([lin[1] for lin in lins])
        Z = np.empty((N, T + 1, n))
        Z[:, 0] = z0
        for k in range(T):
            Z[:, k + 1] = np.einsum("nij,nj->ni", As[:, k], Z[:, k]) + \
                np.einsum("nij,nj->ni", Bs[:, k], U[:, k])
            if offset is not None:
                Z[:, k + 1] += np.stack([lin[2][k] for lin in lins])
        if isinstance(measurement, MeasurementCost):
            a = np.einsum("nkij,nkj->nki", C, Z[:, 1:])
            d = Z[:, 1:] - z_goal
            s = self.config.score_stride
            # ranked on every s-th plan step (the last one included), then the kept one in full
            costs = (s * np.asarray(measurement.values(a[:, ::-1][:, ::s][:, ::-1]),
                                    dtype=np.float64)
                     + measurement.ridge * (d * d).sum((1, 2))
                     + np.einsum("nki,ij,nkj->n", U, self.R, U))
            if s > 1:
                best = int(np.argmin(costs))
                costs = np.full(N, np.inf)
                costs[best] = self._plan_cost(z0, z_goal, U[best], Z[best], lins[best],
                                              measurement)
        else:
            costs = [self._plan_cost(z0, z_goal, U[i], Z[i], lins[i], measurement)
                     for i in range(N)]
        return [(U[i], float(costs[i]), Z[i], lins[i]) for i in range(N)]

    def _plan_line_search(self, z0, z_goal, linearize: Linearize, u_warm, offset, t0,
                          measurement=None, linearize_batch=None) -> Plan:
        """:meth:`plan` with ``config.line_search`` (see :class:`MPCConfig`)."""
        cfg = self.config
        lin_time = [0.0]

        def model_cost(u: np.ndarray):
            # the model's own cost of u: its matrices along u, rolled out (the same mean
            # trajectory the model predicts), so cost(u) is the nonlinear eq. 14
            A, B, off, C, seconds = self._matrices(z0, u, linearize, offset, measurement)
            lin_time[0] += seconds
            z = _rollout(z0, A, B, u, off)
            return self._plan_cost(z0, z_goal, u, z, (A, B, off, C), measurement), z, \
                (A, B, off, C)

        candidates = self._initial_plans(u_warm)
        if linearize_batch is not None and len(candidates) > 1:
            t = time.perf_counter()
            scored = self._score_batch(z0, z_goal, candidates, linearize_batch, offset,
                                       measurement)
            lin_time[0] += time.perf_counter() - t
        else:
            scored = [(u0, *model_cost(u0)) for u0 in candidates]
        u, cost, z, lin = min(scored, key=lambda c: c[1])
        deltas, statuses, times, iters = [], [], [], []
        reason = "max_iters"
        for _ in range(cfg.max_iters):
            t_solve = time.perf_counter()
            sol = self._solve(self._qp_problem(z0, z_goal, u, lin, measurement, z), u, t_solve)
            statuses.append(sol.status)
            times.append(sol.solve_time_s)
            iters.append(sol.solver_iters)
            direction = sol.u - u
            deltas.append(float(np.max(np.abs(direction))))
            if deltas[-1] < cfg.tol:
                reason = "converged"
                break
            beta, step = 1.0, None
            for _ in range(cfg.ls_steps + 1):
                # a convex combination of two points in the box stays in the box
                trial = u + beta * direction
                c, zt, lin_t = model_cost(trial)
                if c < cost:
                    step = (trial, c, zt, lin_t)
                    break
                beta *= 0.5
            if step is None:
                reason = "stationary"
                break
            decrease = cost - step[1]
            u, cost, z, lin = step
            if decrease <= cfg.cost_rtol * max(abs(cost), 1e-12):
                reason = "converged"
                break
        self._last_u = u
        return Plan(
            u=u, z=z, cost=cost, converged=reason != "max_iters", iterations=len(deltas),
            reason=reason, delta_u=tuple(deltas), statuses=tuple(statuses),
            solve_times_s=tuple(times), solver_iters=tuple(iters),
            linearize_time_s=lin_time[0], total_time_s=time.perf_counter() - t0,
        )
