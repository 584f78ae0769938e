"""Settings of the latent MPC (eq. 14); numpy only, so the command line can list them."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["MPCConfig", "BACKENDS", "RANKINGS"]

BACKENDS = ("osqp", "cvxpy")
RANKINGS = ("cost", "closest")


def _freeze(value):
    """Nested tuples for array-valued settings, so the config stays hashable and comparable."""
    if np.ndim(value) == 0:
        return float(value)
    return tuple(_freeze(v) for v in np.asarray(value, dtype=float))


def _positive_int(value) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool) and value >= 1


@dataclass(frozen=True)
class MPCConfig:
    """Settings of the latent MPC (eq. 14). Defaults follow the paper's reference settings.

    Attributes:
        horizon: number of plan steps ``T`` (decision variables ``u_1..u_T``).
        Q_mpc: state weight: a scalar (``q I``), a diagonal ``(Dz,)`` or a PSD matrix ``(Dz, Dz)``.
        R_mpc: control weight: a scalar, ``(Du,)`` or a positive definite ``(Du, Du)``.
        u_min, u_max: control bounds, scalars or ``(Du,)``; ``±inf`` leaves a side unbounded
            (the controller of :mod:`lgssm_ppl.control` reads ``±inf`` as the task's bounds).
        max_iters: safety cap on the re-linearise-and-solve rounds of :meth:`LatentMPC.plan`.
        tol: the plan has converged when the QP's step ``max |v - u| < tol``.
        backend: ``"osqp"`` (direct, condensed) or ``"cvxpy"`` (Parameters, OSQP through cvxpy).
        action_repeat: environment steps one plan step is held for (the released controller uses
            3 plan steps of 3 environment steps); :meth:`LatentMPC.plan` asks ``linearize`` for
            ``horizon * action_repeat`` per-step matrices and composes them.
        eps_abs, eps_rel: OSQP absolute / relative tolerances (both backends).
        polish: OSQP solution polishing (off: OSQP 1.x prints on stdout when it finds no active
            bound to polish on).
        solver_max_iter: OSQP's own iteration cap for one QP.
        initial_plans: plans the line search starts from, the cheapest (by the model's cost)
            kept: the warm start (the previous plan shifted), then zero control, full control at
            either bound, and bang-bang switches between the bounds at mid-horizon (up to 6).
        switch_periods: more initial plans: bang-bang between the bounds, switching every
            ``P // 2`` plan steps, at 4 phases, for each period ``P`` (plan steps).
        rank: how the initial plans are ranked: ``"cost"``, by the model's cost of the whole
            plan; ``"closest"``, by the plan's closest approach to the goal, the lowest per-step
            cost of a :class:`MeasurementCost` along it (for a goal beyond the horizon, as
            the swing-up's from rest: pumping reaches nearer the goal by the horizon's end while
            its summed cost is no lower than holding still). The line search then lowers the
            whole plan's cost from the kept plan either way.
        score_stride: rank the initial plans of a :class:`MeasurementCost` on every
            ``score_stride``-th plan step only (the kept plan's cost is then taken in full).
        ls_steps: halvings of the step tried per line-search round.
        cost_rtol: relative cost decrease below which a plan has converged.
    """

    horizon: int = 9
    Q_mpc: float | tuple = 1.0
    R_mpc: float | tuple = 1.0
    u_min: float | tuple = -np.inf
    u_max: float | tuple = np.inf
    max_iters: int = 30
    tol: float = 1e-4
    backend: str = "osqp"
    action_repeat: int = 1
    eps_abs: float = 1e-7
    eps_rel: float = 1e-7
    polish: bool = False
    solver_max_iter: int = 4000
    initial_plans: int = 1
    switch_periods: tuple = ()
    rank: str = "cost"
    score_stride: int = 1
    ls_steps: int = 5
    cost_rtol: float = 1e-6

    def __post_init__(self):
        for name in ("Q_mpc", "R_mpc", "u_min", "u_max"):
            try:
                object.__setattr__(self, name, _freeze(getattr(self, name)))
            except (TypeError, ValueError):
                raise ValueError(f"MPCConfig.{name} must be a number or a nested sequence of "
                                 f"numbers, got {getattr(self, name)!r}") from None
        for name in ("horizon", "max_iters", "action_repeat", "solver_max_iter", "ls_steps",
                     "score_stride"):
            value = getattr(self, name)
            if not _positive_int(value):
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
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer,
                                                                 np.floating)) \
                    or not np.isfinite(value) or value <= 0:
                raise ValueError(f"MPCConfig.{name} must be a positive number, got {value!r}")
        if self.rank not in RANKINGS:
            raise ValueError(f"MPCConfig.rank must be one of {RANKINGS}, got {self.rank!r}")
        if self.backend not in BACKENDS:
            raise ValueError(
                f"MPCConfig.backend must be one of {BACKENDS}, got {self.backend!r}"
            )
        if not isinstance(self.polish, bool):
            raise ValueError(f"MPCConfig.polish must be true or false, got {self.polish!r}")
