"""The re-linearising planner of eq. 14 (section III-C): a line search on the model's own cost
from the cheapest of a set of initial plans.

Each round linearises the learned dynamics along the plan ``u``, solves the QP
(:class:`~lgssm_ppl.control.planner.qp.CondensedQP`) for ``v``, and takes the step
``u + beta (v - u)`` with the largest ``beta`` in 1, 1/2, ..., ``1/2^ls_steps`` that lowers the
cost of the model's rollout under it. The plan has converged when the step is below ``tol``,
the cost falls by less than ``cost_rtol`` (relative), or no trial step lowers it (a stationary
plan of the model's cost); ``max_iters`` is only a safety cap.
"""
from __future__ import annotations

import time
from typing import Callable, NamedTuple, Optional

import numpy as np

from lgssm_ppl.control.planner.config import MPCConfig
from lgssm_ppl.control.planner.problem import (MeasurementCost, MeasurementGoal, _as_array,
                                               _check_dynamics, _measurement_dim,
                                               _measurement_goal, _problem_cost, _Problem,
                                               _rollout, compose_action_repeat)
from lgssm_ppl.control.planner.qp import CondensedQP

__all__ = ["Plan", "LatentMPC"]

Linearize = Callable[[np.ndarray, np.ndarray], "tuple[np.ndarray, ...]"]


class Plan(NamedTuple):
    """The outcome of :meth:`LatentMPC.plan`: the final QP solution and how it was reached.

    Attributes:
        u: ``(T, Du)`` planned controls; ``u[0]`` is applied (for ``action_repeat`` env steps).
        z: ``(T+1, Dz)`` predicted latents at plan-step resolution, ``z[0] = z0``.
        cost: eq. 14 at ``u`` under the last linearisation.
        converged: the plan settled (``reason`` other than ``"max_iters"``).
        iterations: number of QP solves.
        reason: ``"converged"`` (``max |Δu| < tol``, or a relative cost decrease below
            ``cost_rtol``), ``"stationary"`` (no trial step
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



class LatentMPC(CondensedQP):
    """Receding-horizon controller in latent space (eq. 14).

    Args:
        n: latent dimension ``Dz``; m: control dimension ``Du``; config: :class:`MPCConfig`.

    :meth:`solve` handles one QP for given dynamics; :meth:`plan` re-linearises the model around
    the plan until it settles and remembers the result, so that the next ``plan`` call (the next
    control step) starts from it shifted by one step. Call :meth:`reset` between episodes.
    """

    def __init__(self, n: int, m: int, config: MPCConfig | None = None):
        super().__init__(n, m, config)
        self._last_u: np.ndarray | None = None

    def reset(self) -> None:
        """Forget the previous plan (start of a new episode)."""
        self._last_u = None

    def plan(self, z0, z_goal, linearize: Linearize, u_init=None,
             measurement: "MeasurementGoal | MeasurementCost | None" = None,
             linearize_batch: Optional[Callable] = None) -> Plan:
        """Re-linearise and re-solve eq. 14 until the plan settles (section III-C; the line
        search of the module docstring, from the cheapest of ``config.initial_plans``).

        Args:
            z0, z_goal: ``(Dz,)``.
            linearize: ``(z0 (Dz,), u (T*r, Du)) -> (A (T*r, Dz, Dz), B (T*r, Dz, Du))``, the
                model's matrices along the controls (``r = action_repeat``; the plan's controls
                are passed repeated ``r`` times and the matrices composed per plan step).
            u_init: ``(T, Du)`` first guess (clipped to the bounds); default: the previous plan
                shifted by one step (its last control repeated), or zeros after :meth:`reset`.
            measurement: a :class:`MeasurementGoal` or a :class:`MeasurementCost`: plan on
                the predicted measurement ``C_k z_{k+1}``
                (:mod:`lgssm_ppl.control.planner.problem`); ``linearize`` must then return
                ``(A, B, C)`` with ``C (T*r, Da, Dz)`` (step ``k``'s matrix of ``z_{k+1}``).
            linearize_batch: ``linearize`` for ``N`` plans at once, ``(z0, u (N, T*r, Du)) ->``
                the same matrices with a leading ``N``: the initial plans are then scored in
                one call (and a :class:`MeasurementCost` in one ``values``).
        Returns:
            :class:`Plan`.
        """
        t0 = time.perf_counter()
        cfg = self.config
        T, m = cfg.horizon, self.m
        z0 = _as_array(z0, (self.n,), "z0", "the initial latent (Dz,)")
        z_goal = _as_array(z_goal, (self.n,), "z_goal", "the goal latent (Dz,)")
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
        return self._line_search(z0, z_goal, linearize, u, t0, measurement, linearize_batch)

    def _matrices(self, z0, u, linearize: Linearize, measurement=None):
        """The plan-step ``A, B`` (and with a ``measurement`` goal the ``C`` of each plan step's
        last environment step) of ``linearize`` along the plan ``u``, checked and composed over
        the action repeat, and the seconds ``linearize`` took."""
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
        if r > 1:
            A, B = compose_action_repeat(A, B, r)
        return A, B, C, seconds

    def _qp_problem(self, z0, z_goal, u, lin, measurement, z=None) -> _Problem:
        """The QP of one round around the plan ``u`` with matrices ``lin = (A, B, C)``: a
        :class:`MeasurementCost` is expanded at the plan's predicted measurements."""
        A, B, C = lin
        if isinstance(measurement, MeasurementCost):
            z = _rollout(z0, A, B, u) if z is None else z
            measurement = _measurement_goal(
                measurement.expand(np.einsum("kij,kj->ki", C, z[1:])), A.shape[0])
        return _Problem(z0, z_goal, A, B, self.Q, self.R, self.lo, self.hi, C, measurement)

    def _plan_cost(self, z0, z_goal, u, z, lin, measurement) -> float:
        """The model's cost of the plan ``u`` with latents ``z``: eq. 14, the fixed measurement
        goal's, or a :class:`MeasurementCost`'s ``value`` plus its ridge and ``uᵀ R u``."""
        if isinstance(measurement, MeasurementCost):
            a = np.einsum("kij,kj->ki", lin[2], z[1:])
            d = z[1:] - z_goal
            return float(measurement.value(a)) + measurement.ridge * float((d * d).sum()) \
                + float((u * (u @ self.R)).sum())
        A, B, C = lin
        return _problem_cost(_Problem(z0, z_goal, A, B, self.Q, self.R, self.lo, self.hi, C,
                                      measurement), z, u)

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

    def _score_batch(self, z0, z_goal, plans, linearize_batch, measurement):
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
            Ai, Bi = compose_action_repeat(A[i], B[i], r) if r > 1 else (A[i], B[i])
            lins.append((Ai, Bi, None if C is None else C[i]))
        # all candidates' rollouts at once: z_{k+1} = A_k z_k + B_k u_k
        As, Bs = np.stack([lin[0] for lin in lins]), np.stack([lin[1] for lin in lins])
        Z = np.empty((N, T + 1, n))
        Z[:, 0] = z0
        for k in range(T):
            Z[:, k + 1] = np.einsum("nij,nj->ni", As[:, k], Z[:, k]) + \
                np.einsum("nij,nj->ni", Bs[:, k], U[:, k])
        if isinstance(measurement, MeasurementCost) and self.config.rank == "closest":
            a = np.einsum("nkij,nkj->nki", C, Z[:, 1:])
            closest = np.asarray(measurement.step_values(a), dtype=np.float64).min(1)
            best = int(np.argmin(closest))
            costs = np.full(N, np.inf)
            costs[best] = self._plan_cost(z0, z_goal, U[best], Z[best], lins[best], measurement)
        elif isinstance(measurement, MeasurementCost):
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

    def _line_search(self, z0, z_goal, linearize: Linearize, u_warm, t0, measurement=None,
                     linearize_batch=None) -> Plan:
        """:meth:`plan` from the clipped first guess ``u_warm``."""
        cfg = self.config
        lin_time = [0.0]

        def model_cost(u: np.ndarray):
            # the model's own cost of u: its matrices along u, rolled out (the same mean
            # trajectory the model predicts), so cost(u) is the nonlinear eq. 14
            A, B, C, seconds = self._matrices(z0, u, linearize, measurement)
            lin_time[0] += seconds
            z = _rollout(z0, A, B, u)
            return self._plan_cost(z0, z_goal, u, z, (A, B, C), measurement), z, (A, B, C)

        candidates = self._initial_plans(u_warm)
        if linearize_batch is not None and len(candidates) > 1:
            t = time.perf_counter()
            scored = self._score_batch(z0, z_goal, candidates, linearize_batch, measurement)
            lin_time[0] += time.perf_counter() - t
        else:
            scored = [(u0, *model_cost(u0)) for u0 in candidates]
            if cfg.rank == "closest" and isinstance(measurement, MeasurementCost) and len(scored) > 1:
                closest = [float(np.min(measurement.step_values(
                    np.einsum("kij,kj->ki", c[3][2], c[2][1:])[None]))) for c in scored]
                scored = [scored[int(np.argmin(closest))]]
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
