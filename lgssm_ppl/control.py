"""Closed-loop latent MPC from pixels (section III-C, eq. 14), ``lgssm control``, and the
control experiment of section IV-B.

The controller of one episode::

    z_g = E[z_{T_g} | x^g_{1:T_g}, u^g = 0]            goal images filtered with zero controls
    for k = 0, 1, ...:
        a_k = mu_phi(x_k)                                encoder mean (eq. 5)
        alpha_k = log(1 + L_train / L_k)                 novelty weight (eq. 13), or 1
        A, B, C_k = g_psi(z_{k-1|k-1}, u_{k-1}, h)       learned dynamics (eq. 7)
        p(z_k | a_{0:k}) = KF update of the prediction with a_k ~ N(C_k z_k, R / alpha_k)
        u_{k:k+T} = eq. 14 from z_{k|k} to z_g, re-linearised around the previous plan
        apply u_k

The filter is incremental (one predict and one update per frame, the dynamics' recurrent state
carried along), so a step costs the same at frame 1 and frame 100; it equals
:meth:`LatentDynamicsModel.filter` over the same frames, controls and weights.

Episodes run through :func:`lgssm_ppl.rollout.run_episode`, so a control log has the same
schema as a collected one plus ``/latent``, ``/alpha`` and ``/mpc/plan``. The tracking cost
``sum_k ||q_goal - q_k||^2`` (section IV-B) is computed from the logged ground truth by
:func:`tracking_cost`.
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import time
import warnings
from typing import NamedTuple, Optional, Sequence

import numpy as np
import torch
from torch import Tensor

from lgssm_ppl import kalman
from lgssm_ppl._atomic import atomic_write_text
from lgssm_ppl.dynamics import DynamicsState
from lgssm_ppl.mpc import LatentMPC, MPCConfig, MPCSolveError, OffsetEstimator

__all__ = [
    "FilterState",
    "filter_step",
    "MPCPolicy",
    "goal_images",
    "mpc_config_for",
    "tracking_cost",
    "cost_spec",
    "checkpoint_sha256",
    "run_control",
    "run_control_experiment",
    "format_table",
    "format_experiment",
    "add_cli",
]


# MPC cost spaces of MPCPolicy
COSTS = ("latent", "measurement")
# The default weighs the measurement a = C_g z rather than z itself: a learned latent has
# directions the images do not determine (filtering 3 or 10 static goal frames of a one-hour
# UR10 model leaves z differing by up to 12 units there), and Q_mpc = I on z then steers the
# arm to chase them. "latent" is eq. 14 literally.
DEFAULT_COST = "measurement"

# Section IV-B: 24 control steps of 0.5 s, horizon 9, Q_mpc = R_mpc = I.
DEFAULT_STEPS = 24
DEFAULT_HORIZON = 9
# Goal window: one rendered goal image repeated, filtered with zero controls (section III-C
# allows T_g > 1). It must be long enough for the filter to settle: when the arm rests at the
# goal for the rest of an episode, the filtered latent converges to the stationary mean of
# that image, and a goal latent filtered from fewer frames differs from it, so the controller
# steers the arm away until the two match. Measured on the one-hour UR10 model (clean images,
# 6 starts): 3 frames gave median tracking cost 0.91 and a creep to 0.19 rad after reaching
# the goal; 10 frames 0.46 / 0.10 rad; 25 frames 0.44 / 0.02 rad; 50 and 100 frames 0.47 /
# 0.06 rad.
DEFAULT_GOAL_FRAMES = 25
# Occlusion classes (N_o occurrences of D frames) of the experiment: section IV-B varies both
# without listing the values; these span single short to repeated longer occlusions.
DEFAULT_CLASSES = ((1, 1), (1, 2), (2, 1), (2, 2), (3, 2))
# Ground-truth entries that are angles of an unlimited hinge, reported wrapped to [-pi, pi): a
# tracking error across the wrap is the short way round, not 2 pi minus it.
_PERIODIC_STATES = {"pendulum": ("angle",)}


# --------------------------------------------------------------------------- the filter step


class FilterState(NamedTuple):
    """Where the incremental filter stands after frame k.

    - ``mean (*b, Dz)``, ``cov (*b, Dz, Dz)``: ``p(z_k | a_{0:k}) = N(mean, cov)``
    - ``h (*b, H)``: the dynamics' recurrent state after producing ``C_k`` (``None`` for
      constant dynamics); with ``a`` it is the :class:`lgssm_ppl.dynamics.DynamicsState` that
      continues filtering and that :meth:`LatentDynamicsModel.linearize` starts from
    - ``a (*b, Da)``: the last measurement ``a_k``
    - ``pred_mean (*b, Dz)``: the one-step prediction ``E[z_k | a_{0:k-1}]`` that frame k
      updated (``None`` at frame 0); ``mean - pred_mean`` is the filter's correction
    """

    mean: Tensor
    cov: Tensor
    h: Optional[Tensor]
    a: Tensor
    pred_mean: Optional[Tensor] = None


def filter_step(dynamics, state: Optional[FilterState], a: Tensor, u_prev: Optional[Tensor],
                alpha: Optional[Tensor]) -> FilterState:
    """One frame of the sequential filter of :func:`lgssm_ppl.dynamics.filter_sequential`.

    Frame 0 (``state is None``): ``z_0 ~ N(init_mean, init_cov)``, ``C_0`` from the dynamics'
    learned initial input. Later frames first predict with the matrices the dynamics network
    gives for the last filtered mean, measurement and applied control (eq. 7)::

        A, B, C_k, h = g_psi(z_{k-1|k-1}, a_{k-1}, u_{k-1}, h)
        z_{k|k-1} ~ N(A m + B u_{k-1}, A P A^T + Q)               (eq. 3)

    then update with ``a_k ~ N(C_k z_k, R / alpha_k)`` (eqs. 4, 12); ``alpha_k = 0`` leaves the
    prediction unchanged.

    Args:
        dynamics: the model's :class:`lgssm_ppl.dynamics.LinearGaussianDynamics`.
        state: the previous :class:`FilterState`, or ``None`` at frame 0.
        a: ``(*b, Da)`` measurement ``a_k``; u_prev: ``(*b, Du)`` control applied after the
            previous frame (ignored at frame 0); alpha: ``(*b,)`` weight, ``None`` for 1.
    Returns:
        the :class:`FilterState` after frame k.
    """
    pred = None
    if state is None:
        batch = a.shape[:-1]
        C, h = dynamics.initial(batch)
        mean = dynamics.init_mean.to(a.dtype).expand(*batch, -1)
        cov = dynamics.init_cov.to(a.dtype).expand(*batch, -1, -1)
    else:
        if u_prev is None:
            raise ValueError("filter_step: frames after the first need the control u_prev "
                             "applied since the previous frame")
        A, B, C, h = dynamics.step(state.mean, state.a, u_prev, state.h)
        # z_{k|k-1} = N(A m + B u, A P A^T + Q)
        mean, cov = kalman.predict_step(state.mean, state.cov, A, B, u_prev,
                                        dynamics.Q.to(a.dtype))
        pred = mean
    # p(z_k | a_{0:k}) with R_k = R / alpha_k
    mean, cov, _ = kalman.update_step(mean, cov, a, C, dynamics.R.to(a.dtype), alpha)
    return FilterState(mean, cov, h, a, pred)


# --------------------------------------------------------------------------- the policy


def mpc_config_for(task, horizon: int = DEFAULT_HORIZON, **overrides) -> MPCConfig:
    """The paper's MPC settings (``Q_mpc = R_mpc = I``, horizon 9) with the task's control
    bounds; ``overrides`` are :class:`lgssm_ppl.mpc.MPCConfig` fields."""
    settings = dict(horizon=horizon, Q_mpc=1.0, R_mpc=1.0, u_min=task.action_low.tolist(),
                    u_max=task.action_high.tolist())
    settings.update(overrides)
    return MPCConfig(**settings)


class MPCPolicy:
    """Receding-horizon latent MPC from images, driving :func:`lgssm_ppl.rollout.run_episode`.

    Each :meth:`act` encodes the image it is shown, weighs it with ``alpha`` (the model's
    novelty plugin, or 1 with ``use_alpha=False``), runs one :func:`filter_step`, and, every
    ``mpc_config.action_repeat`` frames, plans eq. 14 with :meth:`LatentMPC.plan` around the
    previous plan shifted by one plan step, linearising with :meth:`model.linearize` from the
    filter's state. The first planned control is returned (held for ``action_repeat`` frames).
    The first ``history - 1`` frames only build the initial latent (zero control).

    Args:
        model: a :class:`lgssm_ppl.model.LatentDynamicsModel` (put in eval mode).
        L_train: training-set mean reconstruction error (the checkpoint's calibration); needed
            for ``use_alpha=True``, and used with ``use_alpha=False`` only to log the score.
        mpc_config: :class:`lgssm_ppl.mpc.MPCConfig` (see :func:`mpc_config_for`); its bounds
            must lie within the task's.
        use_alpha: weigh measurements by eq. 13 (the paper's "with"), or use alpha = 1.
        history: ``T_i``, frames filtered before the first plan (>= 1).
        cost: ``"latent"`` (eq. 14 as in the paper: ``Q_mpc`` weighs ``z - z_g``) or
            ``"measurement"`` (``Q = C_g^T Q_mpc C_g + 1e-3 I`` with ``C_g`` the measurement
            matrix at the goal: distance in the measurement space ``a``, which ignores latent
            directions the images do not determine; ``Q_mpc`` must then be a scalar or
            ``(Da,)``/``(Da, Da)``).
        offset_free: gain in (0, 1] of offset-free MPC (:class:`lgssm_ppl.mpc.OffsetEstimator`):
            the filter's corrections of its one-step predictions, averaged with this weight
            and with each frame's ``alpha``, are added to the plan's model, so a drift the
            model predicts and the system does not show is not steered against. 0 (default)
            plans with the model as learned, as the paper does.

    Call :meth:`set_goal` before the first episode (the goal latent stays until set again).

    ``act`` returns ``extra`` topics: ``/latent`` (filtered mean, covariance diagonal),
    ``/alpha`` (weight used, novelty score, reconstruction error) and, on planning frames,
    ``/mpc/plan`` (planned controls ``(T, Du)``, predicted latents ``(T+1, Dz)``, cost,
    iterations, converged, reason, per-solve statuses, QP and model times, step timings, and
    the latent ``offset (Dz,)`` the plan's model carried: zeros without ``offset_free``).
    A QP the solver fails on is logged with ``reason = "solver_error"`` and an ``error``
    message (no ``cost``), and the previous plan, shifted, is used instead (zero control if
    there is none): never an unchecked control.
    """

    name = "latent_mpc"

    def __init__(self, model, L_train: Optional[float], mpc_config: MPCConfig,
                 use_alpha: bool = True, history: int = 1, cost: str = DEFAULT_COST,
                 offset_free: float = 0.0):
        c = model.config
        if cost not in COSTS:
            raise ValueError(f"cost: expected one of {COSTS}, got {cost!r}")
        if not isinstance(mpc_config, MPCConfig):
            raise ValueError(f"mpc_config: expected an MPCConfig, got {type(mpc_config).__name__}")
        if not isinstance(history, (int, np.integer)) or isinstance(history, bool) or history < 1:
            raise ValueError(f"history: expected an integer >= 1 (frames before the first plan), "
                             f"got {history!r}")
        if L_train is not None and not (np.isfinite(L_train) and L_train > 0):
            raise ValueError(f"L_train: got {L_train!r}, expected the positive mean "
                             "reconstruction error of the training set")
        if use_alpha and L_train is None:
            raise ValueError("use_alpha=True needs L_train (the checkpoint's alpha calibration); "
                             "calibrate the checkpoint or run without alpha")
        self.model = model.eval()
        self.L_train = None if L_train is None else float(L_train)
        self.use_alpha = bool(use_alpha)
        self.history = int(history)
        self.cost = cost
        self.offset = None if not offset_free else OffsetEstimator(c.z_dim, offset_free)
        self.mpc = LatentMPC(c.z_dim, c.u_dim, mpc_config)
        self.config = mpc_config
        self.z_goal: Optional[np.ndarray] = None
        self._dtype = next(model.parameters()).dtype
        self._state: Optional[FilterState] = None
        self._u_prev: Optional[Tensor] = None
        self._u_held = np.zeros(c.u_dim)
        self._plan_u: Optional[np.ndarray] = None
        self._plan_z: Optional[np.ndarray] = None

    # ------------------------------------------------------------------ inputs

    def _images(self, images: np.ndarray, name: str) -> Tensor:
        """float32 ``(T, C, H, W)`` in [0, 1] as a tensor; bad shapes, dtypes, NaNs raise."""
        c = self.model.config
        images = np.asarray(images)
        want = (c.channels, c.image_size, c.image_size)
        if images.ndim != 4 or images.shape[1:] != want or images.shape[0] < 1:
            raise ValueError(f"{name}: got shape {images.shape}, expected (T, {want[0]}, "
                             f"{want[1]}, {want[2]}) float images in [0, 1] (the model's size)")
        if not np.issubdtype(images.dtype, np.floating):
            raise ValueError(f"{name}: got dtype {images.dtype}, expected float in [0, 1]; divide "
                             "uint8 images by 255")
        if not np.isfinite(images).all() or images.min() < 0 or images.max() > 1:
            raise ValueError(f"{name}: expected finite pixel values in [0, 1]")
        return torch.as_tensor(images, dtype=self._dtype)

    def _measure(self, x: Tensor) -> tuple[Tensor, Tensor, Optional[Tensor], Optional[Tensor]]:
        """``x (T, C, H, W)`` -> ``a (T, Da)``, the weights used ``(T,)`` and, when ``L_train``
        is known, the reconstruction errors and novelty scores ``(T,)`` (eq. 13)."""
        # x passed _images' checks: the encoder itself, without model.encode's second check
        a, _ = self.model.encoder(x)
        L = score = None
        if self.L_train is not None:
            # L_k = ||x_k - x_hat_k(a_k)||_F^2 (eq. 13) as model.reconstruction_error computes it,
            # reusing a_k rather than running the encoder a second time
            L = (x - self.model.decode(a)).square().sum((-3, -2, -1))
            score = self.model.novelty(L, self.L_train)
        weight = score if self.use_alpha else torch.ones(x.shape[0], dtype=a.dtype)
        return a, weight, L, score

    # ------------------------------------------------------------------ episode

    @torch.inference_mode()
    def set_goal(self, images: np.ndarray) -> np.ndarray:
        """Goal latent ``z_g`` from a window of goal images (section III-C).

        The images are filtered with zero controls and the same weighting as observations;
        ``z_g`` is the last filtered mean.

        Args:
            images: float32 ``(T_g, C, H, W)`` in [0, 1] (e.g. from :func:`goal_images`).
        Returns:
            ``z_g``, float64 ``(Dz,)``.
        """
        x = self._images(images, "goal images")
        a, weight, _, _ = self._measure(x)
        u = torch.zeros(1, x.shape[0] - 1, self.model.config.u_dim, dtype=a.dtype)
        post = self.model.filter(a[None], u, weight[None])
        self.z_goal = post.means[0, -1].double().numpy().copy()
        if self.cost == "measurement":
            C = post.C[0, -1].double().numpy()  # (Da, Dz)
            Qa = np.asarray(self.config.Q_mpc, float)
            Qa = Qa * np.eye(C.shape[0]) if Qa.ndim == 0 else np.diag(Qa) if Qa.ndim == 1 else Qa
            if Qa.shape != (C.shape[0], C.shape[0]):
                raise ValueError(f"cost='measurement' weighs a ({C.shape[0]} dims): Q_mpc must "
                                 f"be a scalar, ({C.shape[0]},) or {C.shape[0]}x{C.shape[0]}, "
                                 f"got shape {Qa.shape}")
            # a small ridge keeps the QP strictly convex in the directions C_g does not see
            Q = C.T @ Qa @ C + 1e-3 * np.eye(C.shape[1])
            self.mpc = LatentMPC(C.shape[1], self.model.config.u_dim,
                                 dataclasses.replace(self.config, Q_mpc=Q))
        return self.z_goal

    def reset(self, task) -> None:
        """Start an episode on ``task`` (called by ``run_episode`` after the task is reset)."""
        c = self.model.config
        if task.action_dim != c.u_dim or tuple(task.image_shape) != (c.channels, c.image_size,
                                                                     c.image_size):
            raise ValueError(
                f"task {task.name!r} has controls ({task.action_dim},) and images "
                f"{tuple(task.image_shape)}, but the model expects ({c.u_dim},) and "
                f"({c.channels}, {c.image_size}, {c.image_size}); use a checkpoint trained on "
                "this task")
        lo, hi = self.mpc.lo, self.mpc.hi
        if np.any(lo < task.action_low - 1e-12) or np.any(hi > task.action_high + 1e-12):
            raise ValueError(
                f"MPC bounds [{lo.tolist()}, {hi.tolist()}] exceed the task's "
                f"[{task.action_low.tolist()}, {task.action_high.tolist()}]: planned controls "
                "would be clipped; build the config with mpc_config_for(task)")
        if self.z_goal is None:
            raise ValueError("MPCPolicy has no goal: call set_goal(goal images) first")
        self.mpc.reset()
        if self.offset is not None:
            self.offset.reset()
        self._state = None
        self._u_prev = None
        self._u_held = np.clip(np.zeros(c.u_dim), lo, hi)
        self._plan_u = self._plan_z = None

    @torch.inference_mode()
    def act(self, k: int, image_seen: np.ndarray, clean_image: np.ndarray
            ) -> tuple[np.ndarray, dict]:
        """Filter frame ``k`` and return ``(u_k (Du,), extra topics)``; ``clean_image`` is ignored
        (a fair controller sees only the corrupted frame)."""
        if self.z_goal is None:
            raise ValueError("MPCPolicy has no goal: call set_goal(goal images) first")
        if k > 0 and self._state is None:
            raise ValueError(f"act({k}) before act(0): call reset(task) and start at frame 0")
        t0 = time.perf_counter()
        x = self._images(np.asarray(image_seen)[None], "image_seen")
        a, weight, L, score = self._measure(x)
        t1 = time.perf_counter()
        # a batch of one frame: (1, Da), (1,)
        self._state = filter_step(self.model.dynamics, None if k == 0 else self._state, a,
                                  self._u_prev, weight)
        if self.offset is not None and self._state.pred_mean is not None:
            self.offset.update((self._state.mean - self._state.pred_mean)[0].double().numpy(),
                               float(weight[0]))
        t2 = time.perf_counter()
        extra = {
            "/latent": {"step": k, "mean": self._state.mean[0].tolist(),
                        "cov_diag": self._state.cov[0].diagonal().tolist()},
            "/alpha": {"step": k, "alpha": float(weight[0]), "used": self.use_alpha,
                       "score": None if score is None else float(score[0]),
                       "reconstruction_error": None if L is None else float(L[0])},
        }
        r = self.config.action_repeat
        if k + 1 >= self.history and (k + 1 - self.history) % r == 0:
            extra["/mpc/plan"] = self._plan(k)
            self._u_held = self._plan_u[0].copy()
            t3 = time.perf_counter()
            extra["/mpc/plan"]["timing_ms"] = {
                "measure": 1e3 * (t1 - t0), "filter": 1e3 * (t2 - t1),
                "plan": 1e3 * (t3 - t2), "step": 1e3 * (t3 - t0)}
        u = self._u_held.copy()
        self._u_prev = torch.as_tensor(u, dtype=self._dtype)[None]
        return u, extra

    def _plan(self, k: int) -> dict:
        """Plan eq. 14 from the current filtered mean; the ``/mpc/plan`` payload."""
        s = self._state
        z0 = s.mean[0].double().numpy()
        state = DynamicsState(s.h, s.a)
        dtype = self._dtype

        def linearize(z0_: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            A, B = self.model.linearize(torch.as_tensor(z0_, dtype=dtype)[None], state,
                                        torch.as_tensor(u, dtype=dtype)[None])
            return A[0].double().numpy(), B[0].double().numpy()

        T = self.config.horizon
        if self._plan_u is None:
            u_init, z_shifted = None, np.repeat(z0[None], T + 1, 0)
        else:
            # warm start: the previous plan (solved or fallback) shifted by one plan step
            u_init = np.concatenate([self._plan_u[1:], self._plan_u[-1:]])
            z_shifted = np.concatenate([z0[None], self._plan_z[2:], self._plan_z[-1:]])
        offset = None if self.offset is None else self.offset.d.copy()
        logged = np.zeros(self.mpc.n) if offset is None else offset
        try:
            plan = self.mpc.plan(z0, self.z_goal, linearize, u_init, offset=offset)
        except MPCSolveError as err:
            warnings.warn(f"MPC solve failed at frame {k} ({err}); using the previous plan "
                          "shifted by one step", RuntimeWarning, stacklevel=3)
            self._plan_u = (np.clip(np.zeros((T, self.mpc.m)), self.mpc.lo, self.mpc.hi)
                            if u_init is None else u_init)
            self._plan_z = z_shifted
            # no "cost" key here and no "error" key on success: a topic's JSON schema is
            # inferred from its first message, so a key keeps one type throughout
            return {"step": k, "u": self._plan_u, "z": self._plan_z, "converged": False,
                    "iterations": 0, "reason": "solver_error", "error": str(err),
                    "delta_u": [], "statuses": [], "solver_iters": [],
                    "qp_time_s": 0.0, "linearize_time_s": 0.0, "total_time_s": 0.0,
                    "offset": logged.tolist()}
        self._plan_u, self._plan_z = plan.u, plan.z
        return {"step": k, "u": plan.u, "z": plan.z, "cost": plan.cost,
                "converged": plan.converged, "iterations": plan.iterations,
                "reason": plan.reason, "delta_u": list(plan.delta_u),
                "statuses": list(plan.statuses), "solver_iters": list(plan.solver_iters),
                "qp_time_s": float(sum(plan.solve_times_s)),
                "linearize_time_s": plan.linearize_time_s, "total_time_s": plan.total_time_s,
                "offset": logged.tolist()}


def goal_images(task, goal_state: np.ndarray, frames: int = DEFAULT_GOAL_FRAMES) -> np.ndarray:
    """The goal window: the task rendered at ``goal_state``, ``frames`` times (float32
    ``(frames, C, H, W)``). Resets the task to ``goal_state``; call before an episode starts."""
    if frames < 1:
        raise ValueError(f"goal frames: expected >= 1, got {frames}")
    task.reset(state=np.asarray(goal_state, dtype=np.float64))
    # The scene is static at rest, so one render serves the whole window.
    return np.repeat(task.observe()[None], frames, axis=0)


# --------------------------------------------------------------------------- tracking cost


def cost_spec(task_name: str, state_names: Sequence[str]) -> tuple[list[int], list[int]]:
    """Which ground-truth entries are the positions ``q`` of the tracking cost, and which of
    those are wrapped angles: ``(dims, periodic)`` as index lists into the state vector.

    Positions are the entries whose name does not end in ``velocity`` (UR10: ``q2, q3``;
    pendulum: the angle, which is wrapped)."""
    names = list(state_names)
    dims = [i for i, n in enumerate(names) if not n.endswith("velocity")]
    wrapped = _PERIODIC_STATES.get(task_name, ())
    return dims, [i for i in dims if names[i] in wrapped]


def tracking_cost(states, goal, dims: Optional[Sequence[int]] = None,
                  periodic: Sequence[int] = ()) -> np.ndarray:
    """Cumulative squared tracking error ``sum_k ||q_goal - q_k||^2`` (section IV-B).

    Args:
        states: ground truth ``(*b, K, Ds)`` (an episode's ``/state``, every logged frame).
        goal: ``(*b, Ds)`` goal state (same layout as ``states``).
        dims: state entries that make up ``q`` (default: all; see :func:`cost_spec`).
        periodic: entries (among ``dims``) that are angles wrapped to [-pi, pi); their error is
            taken the short way round.
    Returns:
        float64 ``(*b,)`` (a 0-d array for one episode; ``float()`` it).
    """
    states = np.asarray(states, dtype=np.float64)
    goal = np.asarray(goal, dtype=np.float64)
    if states.ndim < 2 or goal.shape[-1:] != states.shape[-1:]:
        raise ValueError(f"tracking_cost: states must be (*b, K, Ds) and goal (*b, Ds) with the "
                         f"same Ds, got {states.shape} and {goal.shape}")
    if not (np.isfinite(states).all() and np.isfinite(goal).all()):
        raise ValueError("tracking_cost: states and goal must be finite")
    dims = list(range(states.shape[-1])) if dims is None else list(dims)
    err = goal[..., None, :] - states
    for i in periodic:
        if i not in dims:
            raise ValueError(f"tracking_cost: periodic entry {i} is not among dims {dims}")
        err[..., i] = (err[..., i] + np.pi) % (2.0 * np.pi) - np.pi
    return np.square(err[..., dims]).sum((-2, -1))


# --------------------------------------------------------------------------- running episodes


def checkpoint_sha256(path: str | os.PathLike) -> str:
    """Hex SHA-256 of the checkpoint file (logged so a control run names its exact model)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _load(ckpt: str | os.PathLike, task_name: str):
    """``(model, L_train or None, meta)`` from a checkpoint trained on ``task_name``."""
    from lgssm_ppl.train import load_checkpoint

    if not os.path.isfile(ckpt):
        raise FileNotFoundError(f"no checkpoint {os.fspath(ckpt)}")
    model, meta = load_checkpoint(ckpt)
    trained_on = _checkpoint_task(meta)
    if trained_on is not None and trained_on != task_name:
        raise ValueError(f"checkpoint {os.fspath(ckpt)} was trained on task {trained_on!r}, not "
                         f"{task_name!r}; pass --task {trained_on} or another checkpoint")
    L_train = meta.get("L_train")
    return model, (None if L_train is None else float(L_train)), meta


def _checkpoint_task(meta: dict) -> Optional[str]:
    """The task a checkpoint's run config collected its data from (``meta["config"]`` is a
    :class:`lgssm_ppl.config.RunConfig`)."""
    return getattr(getattr(meta.get("config"), "data", None), "task", None)


def _goal_state(task, goal) -> np.ndarray:
    """A full ground-truth goal state from ``None`` (the task's default), a full state, or the
    positions only (velocities zero)."""
    if goal is None:
        return np.asarray(task.goal_state(), dtype=np.float64)
    goal = np.asarray(goal, dtype=np.float64).reshape(-1)
    dims, _ = cost_spec(task.name, task.state_names)
    n = len(task.state_names)
    if goal.shape == (n,):
        return goal
    if goal.shape == (len(dims),):
        full = np.zeros(n)
        full[dims] = goal
        return full
    raise ValueError(f"goal for task {task.name!r}: expected {n} values "
                     f"({', '.join(task.state_names)}) or {len(dims)} positions, got {goal.size}")


def _episode_metadata(policy: MPCPolicy, ckpt_hash: str, ckpt_path: str, goal: np.ndarray,
                      goal_frames: int, extra: dict) -> dict:
    return {
        "checkpoint_sha256": ckpt_hash,
        "checkpoint": os.fspath(ckpt_path),
        "use_alpha": policy.use_alpha,
        "L_train": policy.L_train,
        "history": policy.history,
        "cost": policy.cost,
        "goal_state": goal.tolist(),
        "goal_frames": int(goal_frames),
        "z_goal": policy.z_goal.tolist(),
        "mpc_config": dataclasses.asdict(policy.config),
        "novelty": policy.model.config.novelty,
        **extra,
    }


def _episode_row(rollout, task, goal: np.ndarray, plans: Sequence[dict]) -> dict:
    dims, periodic = cost_spec(task.name, task.state_names)
    converged = [p["converged"] for p in plans]
    states = np.asarray(rollout.states)
    # per-frame distances ||q_g - q_k||, as tracking_cost measures them
    errors = np.sqrt(tracking_cost(states[:, None], goal, dims, periodic))
    # the reference a controller must beat: the cost of holding the start for every frame
    hold = np.repeat(states[:1], len(states), axis=0)
    return {
        "path": rollout.path,
        "cost": float(tracking_cost(states, goal, dims, periodic)),
        "hold_cost": float(tracking_cost(hold, goal, dims, periodic)),
        "final_error": float(errors[-1]),
        "closest_error": float(errors.min()),
        "closest_step": int(errors.argmin()),
        "plans": len(plans),
        "converged": float(np.mean(converged)) if converged else float("nan"),
        "step_ms": float(np.median([p["timing_ms"]["step"] for p in plans])) if plans else
        float("nan"),
    }


class _Recorder:
    """Wraps a policy to keep the ``/mpc/plan`` payloads of an episode for the summary."""

    def __init__(self, policy: MPCPolicy):
        self.policy, self.name, self.plans = policy, policy.name, []

    def reset(self, task) -> None:
        self.plans = []
        self.policy.reset(task)

    def act(self, k, image_seen, clean_image):
        u, extra = self.policy.act(k, image_seen, clean_image)
        if "/mpc/plan" in extra:
            self.plans.append(extra["/mpc/plan"])
        return u, extra


def _run_one(task, recorder: _Recorder, goal: np.ndarray, goal_frames: int, steps: int,
             path: str, seed: int, corruption, start_state, checkpoint: tuple[str, str],
             extra: dict) -> dict:
    """One logged episode from ``start_state`` to ``goal``; its summary row.
    ``checkpoint`` is ``(path, sha256)``, ``extra`` more metadata keys."""
    from lgssm_ppl.rollout import run_episode

    recorder.policy.set_goal(goal_images(task, goal, goal_frames))
    metadata = _episode_metadata(recorder.policy, checkpoint[1], checkpoint[0], goal,
                                 goal_frames, extra)
    # steps controls: steps + 1 frames (the last frame shows where the last control led)
    rollout = run_episode(task, recorder, steps + 1, path, seed, corruption,
                          start_state=start_state, metadata=metadata)
    return _episode_row(rollout, task, goal, recorder.plans)


def run_control(ckpt: str | os.PathLike, task_name: str, out_dir: str | os.PathLike,
                episodes: Optional[int] = None, steps: int = DEFAULT_STEPS, seed: int = 0,
                goal=None, corruption=None, use_alpha: bool = True, history: int = 1,
                cost: str = DEFAULT_COST,
                goal_frames: int = DEFAULT_GOAL_FRAMES, mpc_overrides: Optional[dict] = None,
                task_options: Optional[dict] = None, progress: bool = True,
                offset_free: float = 0.0) -> list[dict]:
    """Closed-loop episodes logged to ``out_dir/control/episode_NNNNN.mcap``.

    Episode ``i`` has seed ``seed + i`` (corruption schedule; random start for tasks without
    ``start_configurations()``) and, where the task has them, starts from start configuration
    ``i mod 6`` (section IV-B).

    Returns:
        one row per episode: ``path, start, cost`` (tracking cost), ``final_error``
        (``||q_goal - q_K||``), ``plans``, ``converged`` (fraction), ``step_ms`` (median).
    """
    from tqdm import tqdm

    from lgssm_ppl.plugins import TASKS
    from lgssm_ppl.rollout import episode_path

    model, L_train, _ = _load(ckpt, task_name)
    ckpt_hash = checkpoint_sha256(ckpt)
    task = TASKS.create(task_name, image_size=model.config.image_size, **(task_options or {}))
    try:
        starts = task.start_configurations() if hasattr(task, "start_configurations") else None
        if episodes is None:
            episodes = len(starts) if starts is not None else 1
        if episodes < 1 or steps < 1:
            raise ValueError(f"need episodes >= 1 and steps >= 1, got {episodes} and {steps}")
        goal = _goal_state(task, goal)
        policy = MPCPolicy(model, L_train, mpc_config_for(task, **(mpc_overrides or {})),
                           use_alpha=use_alpha, history=history, cost=cost,
                           offset_free=offset_free)
        recorder = _Recorder(policy)
        out = os.path.join(os.fspath(out_dir), "control")
        rows = []
        for i in tqdm(range(episodes), desc=f"control {task_name}", unit="ep",
                      disable=not progress):
            start = None if starts is None else starts[i % len(starts)]
            meta = {"episode": i, "trial": None if starts is None else i % len(starts)}
            row = _run_one(task, recorder, goal, goal_frames, steps, episode_path(out, i),
                           seed + i, corruption, start, (os.fspath(ckpt), ckpt_hash), meta)
            rows.append({"episode": i, "start": None if start is None else start.tolist(), **row})
    finally:
        task.close()
    return rows


def run_control_experiment(ckpt: str | os.PathLike, task: str = "ur10",
                           trials: Optional[np.ndarray] = None,
                           occlusion_classes: Sequence[tuple[int, int]] = DEFAULT_CLASSES,
                           repeats: int = 5, out_dir: str | os.PathLike = "logs/control_experiment",
                           seed: int = 0, steps: int = DEFAULT_STEPS, goal=None,
                           kind: str = "obstruction", history: int = 1, cost: str = DEFAULT_COST,
                           goal_frames: int = DEFAULT_GOAL_FRAMES,
                           mpc_overrides: Optional[dict] = None, progress: bool = True,
                           offset_free: float = 0.0) -> list[dict]:
    """The ablation of section IV-B: every trial x occlusion class x repeat, with and without
    alpha, under the same seed (so the same corruption schedule and rectangles).

    Args:
        ckpt: checkpoint path (with its alpha calibration ``L_train``).
        task: task name.
        trials: start states ``(N, Ds)``; default the task's ``start_configurations()``.
        occlusion_classes: ``(N_o, D)`` pairs: ``N_o`` occurrences of ``D`` consecutive frames.
        repeats: runs per trial and class (each a different seed).
        out_dir: MCAPs go to ``out_dir/control/trial{t}_No{N_o}_D{D}_rep{r}_{with|without}.mcap``,
            the table to ``out_dir/control/experiment.json``, the box plots (fig. 6) to
            ``out_dir/figures/tracking_costs.png`` and the report section to
            ``out_dir/results/control.json`` (``lgssm report out_dir`` renders it).
        seed: base seed; run ``(t, class, r)`` uses a seed derived from ``(seed, t, class, r)``.
        kind: corruption kind (:data:`lgssm_ppl.tasks.corruptions.KINDS`).

    Returns:
        one row per run: ``trial, N_o, D, repeat, seed, use_alpha, cost, final_error, path, ...``.
    """
    from tqdm import tqdm

    from lgssm_ppl.plugins import TASKS
    from lgssm_ppl.tasks.corruptions import Corruption

    if repeats < 1:
        raise ValueError(f"repeats: expected >= 1, got {repeats}")
    model, L_train, _ = _load(ckpt, task)
    if L_train is None:
        raise ValueError(f"checkpoint {os.fspath(ckpt)} has no alpha calibration (L_train); the "
                         "experiment compares with and without alpha and needs it")
    ckpt_hash = checkpoint_sha256(ckpt)
    env = TASKS.create(task, image_size=model.config.image_size)
    out = os.path.join(os.fspath(out_dir), "control")
    rows = []
    try:
        trials = np.asarray(env.start_configurations() if trials is None else trials, float)
        if trials.ndim != 2 or trials.shape[1] != len(env.state_names):
            raise ValueError(f"trials: expected start states (N, {len(env.state_names)}), got "
                             f"{trials.shape}")
        goal = _goal_state(env, goal)
        config = mpc_config_for(env, **(mpc_overrides or {}))
        recorders = {flag: _Recorder(MPCPolicy(model, L_train, config, use_alpha=flag,
                                               history=history, cost=cost,
                                               offset_free=offset_free))
                     for flag in (True, False)}
        jobs = [(t, c, r) for t in range(len(trials)) for c in range(len(occlusion_classes))
                for r in range(repeats)]
        bar = tqdm(total=2 * len(jobs), desc=f"control experiment {task}", unit="ep",
                   disable=not progress)
        for t, c, r in jobs:
            N_o, D = occlusion_classes[c]
            corruption = Corruption(kind=kind, N_o=int(N_o), D=int(D))
            run_seed = int(np.random.SeedSequence([seed, t, c, r]).generate_state(1)[0])
            for flag, recorder in recorders.items():
                label = "with" if flag else "without"
                path = os.path.join(out, f"trial{t}_No{N_o}_D{D}_rep{r}_{label}.mcap")
                meta = {"trial": t, "repeat": r, "experiment": "control"}
                row = _run_one(env, recorder, goal, goal_frames, steps, path, run_seed,
                               corruption, trials[t], (os.fspath(ckpt), ckpt_hash), meta)
                rows.append({"trial": t, "N_o": int(N_o), "D": int(D), "repeat": r,
                             "seed": run_seed, "use_alpha": flag, **row})
                bar.update(1)
        bar.close()
    finally:
        env.close()
    _write_json(os.path.join(out, "experiment.json"), {"checkpoint_sha256": ckpt_hash,
                                                       "rows": rows})
    # the box plots and report section, from the logs as written (what `lgssm replay` reads)
    from lgssm_ppl.experiments import control_costs, load_episodes, record_control

    record_control(control_costs(load_episodes([r["path"] for r in rows], progress=False)),
                   out_dir)
    return rows


def _write_json(path: str, obj) -> None:
    atomic_write_text(path, json.dumps(obj, indent=1))


# --------------------------------------------------------------------------- CLI


def _floats(text: str, what: str) -> list[float]:
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"{what}: expected comma-separated numbers, got {text!r}") from None


def format_table(rows: Sequence[dict]) -> str:
    """The per-episode table ``lgssm control`` prints."""
    head = (f"{'episode':>7}  {'tracking cost':>13}  {'holding start':>13}  "
            f"{'final |q_g-q|':>13}  {'closest (frame)':>15}  {'converged':>9}  "
            f"{'step ms':>7}  file")
    lines = [head]
    for r in rows:
        closest = f"{r['closest_error']:.4f} ({r['closest_step']})"
        lines.append(f"{r['episode']:>7}  {r['cost']:>13.4f}  {r['hold_cost']:>13.4f}  "
                     f"{r['final_error']:>13.4f}  {closest:>15}  {r['converged']:>9.2f}  "
                     f"{r['step_ms']:>7.2f}  {os.path.basename(r['path'])}")
    median = lambda key: np.median([r[key] for r in rows])  # noqa: E731
    lines.append(f"{'median':>7}  {median('cost'):>13.4f}  {median('hold_cost'):>13.4f}  "
                 f"{median('final_error'):>13.4f}  {median('closest_error'):>15.4f}")
    return "\n".join(lines)


def format_experiment(rows: Sequence[dict]) -> str:
    """Median and mean tracking cost with and without alpha per occlusion class, how often the
    run with alpha beat its paired run without (same trial, class, repeat and seed), and the
    median cost of holding the start (the reference a controller must beat)."""
    lines = [f"{'N_o':>3} {'D':>3} {'runs':>5}  {'median with':>11}  {'median without':>14}  "
             f"{'mean with':>9}  {'mean without':>12}  {'with < without':>14}  "
             f"{'holding start':>13}"]
    for N_o, D in dict.fromkeys((r["N_o"], r["D"]) for r in rows):
        with_, without = ([r["cost"] for r in rows if (r["N_o"], r["D"]) == (N_o, D)
                           and r["use_alpha"] is flag] for flag in (True, False))
        wins = np.mean(np.array(with_) < np.array(without))
        hold = np.median([r["hold_cost"] for r in rows if (r["N_o"], r["D"]) == (N_o, D)])
        lines.append(f"{N_o:>3} {D:>3} {len(with_):>5}  {np.median(with_):>11.4f}  "
                     f"{np.median(without):>14.4f}  {np.mean(with_):>9.4f}  "
                     f"{np.mean(without):>12.4f}  {wins:>14.2f}  {hold:>13.4f}")
    return "\n".join(lines)


def _classes(text: str) -> list[tuple[int, int]]:
    try:
        pairs = [tuple(int(v) for v in item.split("x")) for item in text.split(",") if item]
    except ValueError:
        pairs = []
    if not pairs or any(len(p) != 2 for p in pairs):
        raise ValueError(f"--classes: expected N_oxD pairs like '1x1,2x2', got {text!r}")
    return pairs


def _cli_control(args: argparse.Namespace) -> int:
    from lgssm_ppl.tasks.corruptions import Corruption

    if args.threads < 1:
        raise ValueError(f"--threads: expected >= 1, got {args.threads}")
    # Batch-one inference gains nothing from intra-op threads; extra threads only spin against
    # the simulator and renderer (several times slower steps on a busy machine).
    torch.set_num_threads(args.threads)
    corruption = Corruption.parse(args.corrupt) if args.corrupt else None
    overrides = {"backend": args.backend, "action_repeat": args.action_repeat,
                 "max_iters": args.max_iters, "horizon": args.horizon}
    if args.u_max is not None:
        if not (np.isfinite(args.u_max) and args.u_max > 0):
            raise ValueError(f"--u-max: expected a positive bound on |u|, got {args.u_max}")
        overrides.update(u_min=-args.u_max, u_max=args.u_max)
    out = args.out or os.path.dirname(os.path.abspath(args.checkpoint))
    goal = None if args.goal in (None, "default") else _floats(args.goal, "--goal")
    if args.experiment:
        rows = run_control_experiment(
            args.checkpoint, args.task, occlusion_classes=_classes(args.classes),
            repeats=args.repeats, out_dir=out, seed=args.seed, steps=args.steps, goal=goal,
            kind=corruption.kind if corruption else "obstruction", history=args.history,
            cost=args.cost, goal_frames=args.goal_frames, mpc_overrides=overrides,
            offset_free=args.offset_free)
        print(format_experiment(rows))
        return 0
    rows = run_control(
        args.checkpoint, args.task, out, episodes=args.episodes, steps=args.steps,
        seed=args.seed, goal=goal, corruption=corruption, use_alpha=not args.no_alpha,
        history=args.history, cost=args.cost, goal_frames=args.goal_frames,
        mpc_overrides=overrides, offset_free=args.offset_free)
    print(format_table(rows))
    return 0


def add_cli(subparsers) -> None:
    p = subparsers.add_parser(
        "control",
        help="closed-loop latent MPC from images, logged to MCAP",
        description="Run closed-loop episodes with the latent MPC of eq. 14 (section III-C): the "
                    "controller sees only (optionally corrupted) images; each episode is logged "
                    "to OUT/control/episode_NNNNN.mcap with /latent, /alpha and /mpc/plan, and "
                    "the tracking cost sum_k ||q_goal - q_k||^2 is printed per episode.",
    )
    p.add_argument("checkpoint", help="checkpoint file (from lgssm train, with L_train)")
    p.add_argument("--task", required=True, help="task the checkpoint was trained on (ur10, "
                   "pendulum)")
    p.add_argument("--goal", default=None, metavar="STATE",
                   help="goal ground-truth state or positions, comma-separated (default: the "
                        "task's goal_state())")
    p.add_argument("--corrupt", default=None, metavar="SPEC",
                   help="corrupt the images the controller sees, e.g. 'N_o=2,D=2' (obstruction) "
                        "or 'kind=drop,N_o=1,D=3'")
    p.add_argument("--no-alpha", action="store_true",
                   help="weigh every measurement by 1 (the paper's 'without')")
    p.add_argument("--episodes", type=int, default=None,
                   help="episodes (default: one per start configuration, or 1)")
    p.add_argument("--steps", type=int, default=DEFAULT_STEPS,
                   help=f"control steps per episode (default {DEFAULT_STEPS}, section IV-B)")
    p.add_argument("--out", default=None,
                   help="output directory (default: the checkpoint's directory)")
    p.add_argument("--seed", type=int, default=0, help="seed of episode 0 (default 0)")
    p.add_argument("--backend", choices=("osqp", "cvxpy"), default="osqp",
                   help="QP backend (default osqp, direct)")
    p.add_argument("--horizon", type=int, default=DEFAULT_HORIZON,
                   help=f"plan steps T (default {DEFAULT_HORIZON})")
    p.add_argument("--action-repeat", type=int, default=1,
                   help="environment steps each plan step holds its control (released "
                        "controller: --horizon 3 --action-repeat 3; default 1)")
    p.add_argument("--max-iters", type=int, default=10,
                   help="re-linearisation rounds per plan (default 10)")
    p.add_argument("--cost", choices=COSTS, default=DEFAULT_COST,
                   help="eq. 14 on the measurement a = C_g z at the goal (default: it ignores "
                        "latent directions the images do not determine) or on the latent z "
                        "with Q_mpc = I (the paper's literal form)")
    p.add_argument("--u-max", type=float, default=None, metavar="BOUND",
                   help="plan within |u_j| <= BOUND, inside the task's bounds (default: the "
                        "task's bounds); e.g. the speeds the training data explored")
    p.add_argument("--offset-free", type=float, default=0.0, metavar="GAIN",
                   help="offset-free MPC: add the filter's averaged corrections (weight GAIN "
                        "in (0, 1], each frame's also by its alpha) to the plan's model, so a "
                        "drift the model predicts at rest is not steered against (default 0: "
                        "off, the paper's controller)")
    p.add_argument("--history", type=int, default=1,
                   help="frames filtered before the first plan, T_i (default 1)")
    p.add_argument("--goal-frames", type=int, default=DEFAULT_GOAL_FRAMES,
                   help=f"goal images filtered for the goal latent, T_g (default "
                        f"{DEFAULT_GOAL_FRAMES})")
    p.add_argument("--experiment", action="store_true",
                   help="run the section IV-B ablation instead: every start configuration x "
                        "occlusion class x repeat, with and without alpha under one seed (the "
                        "corruption kind comes from --corrupt, default obstruction)")
    classes = ",".join(f"{n}x{d}" for n, d in DEFAULT_CLASSES)
    p.add_argument("--classes", default=classes, metavar="N_OxD,...",
                   help=f"occlusion classes for --experiment (default {classes})")
    p.add_argument("--repeats", type=int, default=5,
                   help="runs per trial and class for --experiment (default 5)")
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads (default 1: fastest for one image per step)")
    p.set_defaults(func=_cli_control)
