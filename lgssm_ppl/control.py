"""The closed-loop latent MPC policy from pixels (section III-C, eq. 14).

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

The filter step is :func:`lgssm_ppl.dynamics.filter_step`. Episodes and the experiment of
section IV-B run in :mod:`lgssm_ppl.closed_loop`; ``lgssm control`` is :mod:`lgssm_ppl.control_cli`.
"""
from __future__ import annotations

import dataclasses
import time
import warnings
from typing import Optional

import numpy as np
import torch
from torch import Tensor

from lgssm_ppl.control_settings import (COSTS, DEFAULT_COST, DEFAULT_GOAL_FRAMES, DEFAULT_HORIZON,
                                        DEFAULT_MAX_ITERS)
# FilterState and filter_step are re-exported: control.py was their home
from lgssm_ppl.dynamics import DynamicsState, FilterState, filter_step, rollout
from lgssm_ppl.mcap_log import ALPHA_TOPIC, LATENT_TOPIC, PLAN_TOPIC
from lgssm_ppl.mpc import (LatentMPC, MeasurementCost, MeasurementGoal, MPCConfig, MPCSolveError,
                           OffsetEstimator)
from lgssm_ppl.novelty import FrameStatistics, NoveltyCalibration, as_novelty

__all__ = ["FilterState", "filter_step", "MPCPolicy", "CatchSettings", "catch_settings_for",
           "goal_images", "mpc_config_for"]


# --------------------------------------------------------------------------- the policy


def _paper_settings(task) -> dict:
    """The paper's MPC settings with the task's control bounds, line search on (the base of
    :func:`mpc_config_for` and :func:`catch_settings_for`)."""
    return dict(horizon=DEFAULT_HORIZON, Q_mpc=1.0, R_mpc=1.0, u_min=task.action_low.tolist(),
                u_max=task.action_high.tolist(), line_search=True, max_iters=DEFAULT_MAX_ITERS)


def mpc_config_for(task, horizon: Optional[int] = None, **overrides) -> MPCConfig:
    """The paper's MPC settings (``Q_mpc = R_mpc = I``, horizon 9) with the task's control
    bounds, re-linearised to convergence by a line search on the model's own cost (at most
    ``DEFAULT_MAX_ITERS`` rounds; ``line_search=False`` is the damped iteration to a cap),
    then the task's ``control_defaults`` (the pendulum's: horizon 15, ``R_mpc = 0.01``, 6
    initial plans), then ``horizon`` and ``overrides`` (:class:`lgssm_ppl.mpc.MPCConfig`
    fields; ``None`` values are ignored)."""
    settings = _paper_settings(task)
    settings.update(getattr(task, "control_defaults", None) or {})
    settings.update({k: v for k, v in dict(overrides, horizon=horizon).items() if v is not None})
    return MPCConfig(**settings)


@dataclasses.dataclass(frozen=True)
class CatchSettings:
    """A second planner for ``MPCPolicy(catch=...)``: ``config`` plans on the measurement cost
    while the frame just seen is within ``enter`` of the goal frame, until it is beyond
    ``leave`` (blurred image distances, :class:`lgssm_ppl.image_cost.ImageGoalCost` at scale
    1000: on the shipped pendulum model 7.2 is the pole 0.2 rad off upright, 26 is 0.5 rad)."""

    config: MPCConfig
    enter: float
    leave: float
    # the catch plans with the mirror policy (MPCPolicy's ``mirror``), the main planner on the
    # frames as seen
    mirror: bool = False
    # catch plans start from the filter over the last this many frames (None: as the main
    # planner's, MPCPolicy's ``filter_window``)
    filter_window: Optional[int] = None

    def __post_init__(self):
        if not isinstance(self.config, MPCConfig):
            raise ValueError(f"CatchSettings.config: expected an MPCConfig, got "
                             f"{type(self.config).__name__}")
        for name in ("enter", "leave"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) \
                    or not np.isfinite(v) or v <= 0:
                raise ValueError(f"CatchSettings.{name}: expected a positive number (a blurred "
                                 f"image distance to the goal frame), got {v!r}")
        if not isinstance(self.mirror, bool):
            raise ValueError(f"CatchSettings.mirror: expected true or false, got {self.mirror!r}")
        w = self.filter_window
        if w is not None and (isinstance(w, bool) or not isinstance(w, (int, np.integer)) or w < 1):
            raise ValueError(f"CatchSettings.filter_window: expected None or an integer >= 1, "
                             f"got {w!r}")
        if self.leave < self.enter:
            raise ValueError(f"CatchSettings: leave ({self.leave}) must be >= enter "
                             f"({self.enter}), or the planners would alternate every frame")


def catch_settings_for(task, **overrides) -> Optional[CatchSettings]:
    """The task's ``control_catch`` (``{"defaults": MPCConfig fields, "enter": d, "leave": d,
    "mirror": bool, "filter_window": W}``)
    as :class:`CatchSettings` with the task's bounds (:func:`mpc_config_for` with those
    defaults in place of the task's own), or ``None`` when the task has none."""
    spec = getattr(task, "control_catch", None)
    if not spec:
        return None
    settings = _paper_settings(task)
    settings.update(spec.get("defaults", {}))
    settings.update({k: v for k, v in overrides.items() if v is not None})
    return CatchSettings(MPCConfig(**settings), float(spec["enter"]), float(spec["leave"]),
                         mirror=bool(spec.get("mirror", False)),
                         filter_window=spec.get("filter_window"))


class MPCPolicy:
    """Receding-horizon latent MPC from images, driving :func:`lgssm_ppl.rollout.run_episode`.

    Each :meth:`act` encodes the image it is shown, weighs it with ``alpha`` (the model's
    novelty plugin, or 1 with ``use_alpha=False``), runs one :func:`~lgssm_ppl.dynamics.filter_step`, and, every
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
            ``(Da,)``/``(Da, Da)``), or ``"measurement_per_step"``: the model's predicted
            measurement ``C_k z_k`` at every plan step against the goal images' encoded
            measurement ``a_g``, ``Σ ‖C_k z_k - a_g‖²_{Q_mpc} + 1e-3 ‖z_k - z_g‖²``
            (:class:`lgssm_ppl.mpc.MeasurementGoal`). The fixed ``C_g`` is the goal's
            linearisation of the images; a plan that swings round passes through poses far from
            it, where only the model's own ``C_k`` says what the image will show. Or
            ``"image"``: the decoded predicted frame against the goal frame, both blurred
            (:class:`lgssm_ppl.image_cost.ImageGoalCost`, ``Q_mpc`` scales it): a learned
            measurement's distance to the goal can fall again far from it (the pendulum's:
            a hill at 1 rad off upright, a valley at 2 rad), the blurred image distance grows.
        offset_free: gain in (0, 1] of offset-free MPC (:class:`lgssm_ppl.mpc.OffsetEstimator`):
            the filter's corrections of its one-step predictions, averaged with this weight
            and with each frame's ``alpha``, are added to the plan's model, so a drift the
            model predicts and the system does not show is not steered against. 0 (default)
            plans with the model as learned, as the paper does.
        mirror: for a task whose mirror image is an episode of it (``mirror_symmetric``: the
            pendulum), also filter the mirrored frames (flipped left-right) with the negated
            controls, and plan in whichever of the two views the model explains better: the
            larger sum over the last ``mirror_window`` (4) frames of each frame's
            log-likelihood predicted open loop from the filter ``mirror_lookahead`` (3) frames
            before (the filter's own one-step terms, eq. 9, before frame 3). A plan made in the
            mirrored view is applied negated.
            Both filters run on every frame, so a switch of view starts from a filter that has
            seen the whole episode. A learned model need not be symmetric where the system is:
            the shipped pendulum model explains a fast approach through upright from one side
            far worse than its mirror image, and predicts it wrongly. Scored open loop over 3
            frames, the first plan picks the view that predicts fast approaches well in 93 % of
            97 balance starts, against 57 % for the one-step terms (which a wrong model's own
            filter corrects frame by frame). Then a check of where each view's model is
            going: both views are predicted ``mirror_manifold_horizon`` (10) frames ahead at
            zero control, and the chosen view is left for the other when its predicted frames,
            decoded, are frames the autoencoder reproduces ``mirror_manifold_ratio`` (4) times
            worse than the other view's and ``mirror_manifold_floor`` (10) times worse than
            the training frames (``L_train``; the largest reconstruction error ``L`` of
            eq. 13 over the horizon, the score alpha reads on a seen frame): a latent that
            leaves the frames the model knows decodes to a ghost of a pole. Each plan logs
            both views' errors (``view_rec``). Not with ``offset_free``.
        filter_window: ``None`` (default) plans from the filter over every frame of the
            episode, as the paper does. ``W >= 1`` plans from the filter re-run over the last
            ``W`` frames only (their measurements, the weights the online filter gave them,
            the controls between them), from the model's initial prior. A model is trained on
            windows of ``train.window`` frames (24 for the pendulum's recipe), and its
            recurrent dynamics state drifts off what it learned over longer runs: on the
            shipped pendulum model's swing-up logs (165 frames within 0.6 rad of upright),
            the 10-step predicted angle was off by 0.63 rad (median over the steps)
            filtering every frame, 0.16 over the last 16-24 frames and 0.55 over the last 32.
            The online filter still runs on every frame (alpha's gate, ``/latent``, the mirror
            policy's evidence); with ``mirror`` both views' plans start from their window.
        catch: ``None`` (default), or a :class:`CatchSettings`: a second planner (its own
            :class:`MPCConfig`, on the ``"measurement"`` cost with ``C_g``: a balancing
            controller) takes over while the frame just seen is near the goal, and hands back
            when it is far: the blurred distance of its encoded measurement's decoded frame to
            the goal frame (:class:`lgssm_ppl.image_cost.ImageGoalCost`, scale 1000) below
            ``enter`` starts it, above ``leave`` stops it. A swing-up's long plan on the image
            cost pumps energy in but is a poor balancer: the shipped pendulum model's swing-up
            brought the pole to upright at rest again and again and lost it within a few
            frames. Each planner keeps its own warm start (the catch starts afresh from its
            initial plans on entering); ``/mpc/plan`` logs ``mode`` (``"catch"`` or
            ``"main"``) and ``gate`` (the distance). ``CatchSettings(mirror=True)``: the catch
            plans with the mirror policy (as ``mirror`` does, both views filtered on every
            frame), the main planner on the frames as seen.

    Call :meth:`set_goal` before the first episode (the goal latent stays until set again).

    ``act`` returns ``extra`` topics: ``/latent`` (filtered mean, covariance diagonal),
    ``/alpha`` (weight used, novelty score, reconstruction error) and, on planning frames,
    ``/mpc/plan`` (planned controls ``(T, Du)``, predicted latents ``(T+1, Dz)``, cost,
    iterations, converged, reason, per-solve statuses, QP and model times, step timings, the
    latent ``offset (Dz,)`` the plan's model carried: zeros without ``offset_free``, and the
    ``view`` it was planned in: 1, or -1 for the mirrored frames with ``mirror``, whose
    planned controls are applied negated).
    A QP the solver fails on is logged with ``reason = "solver_error"`` and an ``error``
    message (no ``cost``), and the previous plan, shifted, is used instead (zero control if
    there is none): never an unchecked control.
    """

    name = "latent_mpc"
    # ``mirror``: the last frames whose log-likelihood terms choose the view
    mirror_window = 4
    # ``mirror``: a view is left only for one better by more than this (nats of log-likelihood)
    mirror_margin = 0.0
    # ``mirror``: 0 scores each frame by the filter's one-step term; m > 0 by the log-likelihood
    # of frame k predicted open loop from the filter at frame k - m (frames k >= m; the one-step
    # terms before). 3 against 0 on 400 balance starts: 9 against 13 fell
    mirror_lookahead = 3
    # ``mirror``: the chosen view is left for the other when its zero-control prediction over
    # the next ``mirror_manifold_horizon`` frames decodes to frames the autoencoder reproduces
    # more than ``mirror_manifold_ratio`` times worse (largest eq.-13 error L); 0 turns it
    # off. On 600 balance starts (seeds 0-599) with the shipped model: 9 against 15 fell
    # (paired: 6 saved, none lost)
    mirror_manifold_ratio = 4.0
    mirror_manifold_horizon = 10
    # ... and only when that error is also above this many times the training frames' mean
    # reconstruction error (the checkpoint's L_train, alpha's calibration; none without it):
    # near upright both views' predictions of a falling pole differ by 4x in half the plans,
    # and without the floor the views swapped twice as often (10 fell; 19.5 ms a step)
    mirror_manifold_floor = 10.0

    def __init__(self, model, L_train: Optional[float], mpc_config: MPCConfig,
                 use_alpha: bool = True, history: int = 1, cost: str = DEFAULT_COST,
                 offset_free: float = 0.0, mirror: bool = False,
                 filter_window: Optional[int] = None, catch: Optional["CatchSettings"] = None):
        c = model.config
        if catch is not None and not isinstance(catch, CatchSettings):
            raise ValueError(f"catch: expected None or a CatchSettings, got "
                             f"{type(catch).__name__}")
        if catch is not None and catch.mirror and offset_free:
            raise ValueError("a catch planner with mirror=True plans in either of two views; "
                             "offset_free's estimate belongs to one of them: use one or the other")
        if filter_window is not None and (
                isinstance(filter_window, bool) or not isinstance(filter_window, (int, np.integer))
                or filter_window < 1):
            raise ValueError(f"filter_window: expected None (every frame) or an integer >= 1 "
                             f"(frames the plan's filter is re-run over), got {filter_window!r}")
        if not isinstance(mirror, bool):
            raise ValueError(f"mirror: expected true or false, got {mirror!r}")
        if mirror and offset_free:
            raise ValueError("mirror=True plans in either of two views; offset_free's estimate "
                             "belongs to one of them: use one or the other")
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
        # the model's NOVELTY plugin: a per-frame score, and for gated plugins (innovation,
        # combined) a gate inside the filter step against the frame's one-step prediction
        self._novelty = as_novelty(model.novelty)
        cal = getattr(model, "novelty_calibration", None)
        if cal is None or (self.L_train is not None and cal.L_train != self.L_train):
            cal = NoveltyCalibration(L_train=self.L_train) if cal is None else \
                dataclasses.replace(cal, L_train=self.L_train)
        self._calibration = cal
        if use_alpha and self.L_train is not None and self._novelty.gate:
            cal.need("innovation", "innovation_first")  # a clear error now, not at frame 2
        self._gate = None
        self.use_alpha = bool(use_alpha)
        self.history = int(history)
        self.cost = cost
        self.offset = None if not offset_free else OffsetEstimator(c.z_dim, offset_free)
        self.mpc = LatentMPC(c.z_dim, c.u_dim, mpc_config)
        self.config = mpc_config
        self.z_goal: Optional[np.ndarray] = None
        # a per-step measurement goal or cost (the costs other than "latent" and "measurement")
        self._measurement: Optional[MeasurementGoal | MeasurementCost] = None
        self._dtype = next(model.parameters()).dtype
        self._state: Optional[FilterState] = None
        self._u_prev: Optional[Tensor] = None
        self._u_held = np.zeros(c.u_dim)
        self._plan_u: Optional[np.ndarray] = None
        self._plan_z: Optional[np.ndarray] = None
        self.mirror = mirror
        # the mirrored view's filter and each view's recent log-likelihood terms
        self._state_m: Optional[FilterState] = None
        self._gate_m = None
        self._evidence: list[list[float]] = [[], []]
        self._evidence_1: list[list[float]] = [[], []]  # the one-step terms (before frame m)
        # ``mirror_lookahead``: both views' last filter states, measurements, controls, weights
        self._recent: list[tuple] = []
        self._view = 1.0  # +1: the frames as seen; -1: their mirror image (controls negated)
        self._view_rec: Optional[list] = None  # the last manifold check's errors (logged)
        self._planning: tuple = (None, None)  # the filter states the current plan starts from
        self.catch = catch
        self._catch_mpc: Optional[LatentMPC] = None
        self._catch_gate = None  # the distance to the goal frame that starts and stops the catch
        self._catching = False
        self._stashed: tuple = (None, None)  # the idle planner's last plan (u, z)
        self._a_seen: Optional[Tensor] = None
        self._gate_value: Optional[float] = None
        self.filter_window = None if filter_window is None else int(filter_window)
        # ``filter_window``: per view, the last frames' (a_k, weight used, u_{k-1})
        self._window: list[list[tuple]] = [[], []]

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
        a, scale = self.model.encoder(x)
        L = score = None
        if self.L_train is not None:
            # L_k = ||x_k - x_hat_k(a_k)||_F^2 (eq. 13) as model.reconstruction_error computes it,
            # reusing a_k rather than running the encoder a second time
            L = (x - self.model.decode(a)).square().sum((-3, -2, -1))
            score = self._novelty.frame_alpha(FrameStatistics(L, scale.log()), self._calibration)
            if score is None:  # a gate-only plugin: every frame starts at 1, the filter gates it
                score = torch.ones(x.shape[0], dtype=a.dtype)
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
        if self.cost == "latent":
            self._set_catch_goal(x[-1], post.C[0, -1].double().numpy())
            return self.z_goal
        C = post.C[0, -1].double().numpy()  # (Da, Dz)
        q = np.asarray(self.config.Q_mpc, float)
        Q = 1.0  # the latent weight of the costs on a C_k-weighted measurement: only the ridge
        if self.cost == "image":
            from lgssm_ppl.image_cost import ImageGoalCost

            if q.ndim:
                raise ValueError(f"cost='image' scales the image distance by a scalar Q_mpc, got "
                                 f"shape {q.shape}")
            self._measurement = ImageGoalCost(self.model.decode, x[-1], C.shape[0],
                                              scale=1000.0 * float(q))
        else:
            Qa = q * np.eye(C.shape[0]) if q.ndim == 0 else np.diag(q) if q.ndim == 1 else q
            if Qa.shape != (C.shape[0], C.shape[0]):
                raise ValueError(f"cost={self.cost!r} weighs a ({C.shape[0]} dims): Q_mpc must "
                                 f"be a scalar, ({C.shape[0]},) or {C.shape[0]}x{C.shape[0]}, "
                                 f"got shape {Qa.shape}")
            if self.cost == "measurement_per_step":
                # the goal images' own measurement (weighted as observations are), and C_k
                # along each plan from the model
                w = weight.double().clamp_min(0)
                a_goal = ((a.double() * w[:, None]).sum(0) / w.sum().clamp_min(1e-12)).numpy()
                self._measurement = MeasurementGoal(a_goal, Qa, 1e-3)
            else:
                # a small ridge keeps the QP strictly convex in the directions C_g does not see
                Q = C.T @ Qa @ C + 1e-3 * np.eye(C.shape[1])
        self.mpc = LatentMPC(C.shape[1], self.model.config.u_dim,
                             dataclasses.replace(self.config, Q_mpc=Q))
        self._set_catch_goal(x[-1], C)
        return self.z_goal

    def _set_catch_goal(self, goal_image: Tensor, C: np.ndarray) -> None:
        """``catch``: its planner on the measurement cost at the goal's ``C_g`` and its gate."""
        if self.catch is None:
            return
        from lgssm_ppl.image_cost import ImageGoalCost

        config = self.catch.config
        q = np.asarray(config.Q_mpc, float)
        if q.ndim:
            raise ValueError(f"catch: its config's Q_mpc weighs the measurement by a scalar, got "
                             f"shape {q.shape}")
        Q = float(q) * C.T @ C + 1e-3 * np.eye(C.shape[1])
        self._catch_mpc = LatentMPC(C.shape[1], self.model.config.u_dim,
                                    dataclasses.replace(config, Q_mpc=Q))
        self._catch_gate = ImageGoalCost(self.model.decode, goal_image, C.shape[0])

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
        if self.mirror:
            from lgssm_ppl.tasks.base import require_mirror_symmetric

            require_mirror_symmetric(task, "mirror=True",
                                     fix="pass mirror=False (lgssm control --no-mirror)")
        elif self._mirrored:
            from lgssm_ppl.tasks.base import require_mirror_symmetric

            require_mirror_symmetric(task, "a catch planner with mirror=True",
                                     fix="use CatchSettings(mirror=False) (lgssm control "
                                     "--no-catch turns the catch off)")
        if self._mirrored and not np.allclose(lo, -hi):
            raise ValueError(f"mirror=True negates planned controls: the MPC bounds must be "
                             f"symmetric, got [{lo.tolist()}, {hi.tolist()}]")
        if np.any(lo < task.action_low - 1e-12) or np.any(hi > task.action_high + 1e-12):
            raise ValueError(
                f"MPC bounds [{lo.tolist()}, {hi.tolist()}] exceed the task's "
                f"[{task.action_low.tolist()}, {task.action_high.tolist()}]: planned controls "
                "would be clipped; build the config with mpc_config_for(task)")
        if self.z_goal is None:
            raise ValueError("MPCPolicy has no goal: call set_goal(goal images) first")
        if self._mirrored:
            self._check_manifold_settings()
        if self.catch is not None:
            clo, chi = self._catch_mpc.lo, self._catch_mpc.hi
            if not (np.allclose(clo, lo) and np.allclose(chi, hi)):
                raise ValueError(f"catch: its config's bounds [{clo.tolist()}, {chi.tolist()}] "
                                 f"must be the main planner's [{lo.tolist()}, {hi.tolist()}]; "
                                 "build both with mpc_config_for(task)")
            self._catch_mpc.reset()
        self._catching = False
        self._stashed = (None, None)
        self._a_seen = None
        self.mpc.reset()
        if self.offset is not None:
            self.offset.reset()
        self._state = None
        self._u_prev = None
        self._u_held = np.clip(np.zeros(c.u_dim), lo, hi)
        self._plan_u = self._plan_z = None
        self._state_m = None
        self._evidence = [[], []]
        self._evidence_1 = [[], []]
        self._recent = []
        self._view = 1.0
        self._view_rec = None
        self._window = [[], []]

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
        if k == 0:
            self._gate = self._novelty.alpha_fn(self._calibration) if self.use_alpha else None
        used = []

        def gate(*args):  # the gated weight, recorded for the /alpha topic
            used.append(self._gate(*args))
            return used[-1]

        self._state = filter_step(self.model.dynamics, None if k == 0 else self._state, a,
                                  self._u_prev, weight, alpha_fn=gate if self._gate else None)
        if used:
            weight = used[0].reshape(weight.shape)
        self._remember(0, a, weight, self._u_prev)
        self._a_seen = a
        if self._mirrored:
            self._filter_mirror(k, x, a, weight)
        if self.offset is not None and self._state.pred_mean is not None:
            self.offset.update((self._state.mean - self._state.pred_mean)[0].double().numpy(),
                               float(weight[0]))
        t2 = time.perf_counter()
        extra = {
            LATENT_TOPIC: {"step": k, "mean": self._state.mean[0].tolist(),
                        "cov_diag": self._state.cov[0].diagonal().tolist()},
            ALPHA_TOPIC: {"step": k, "alpha": float(weight[0]), "used": self.use_alpha,
                       "score": None if score is None else float(score[0]),
                       "reconstruction_error": None if L is None else float(L[0])},
        }
        r = self.config.action_repeat
        if k + 1 >= self.history and (k + 1 - self.history) % r == 0:
            extra[PLAN_TOPIC] = self._plan(k)
            # the plan is made (and kept for the warm start) in its view's controls
            self._u_held = self._view * self._plan_u[0]
            t3 = time.perf_counter()
            extra[PLAN_TOPIC]["timing_ms"] = {
                "measure": 1e3 * (t1 - t0), "filter": 1e3 * (t2 - t1),
                "plan": 1e3 * (t3 - t2), "step": 1e3 * (t3 - t0)}
        u = self._u_held.copy()
        self._u_prev = torch.as_tensor(u, dtype=self._dtype)[None]
        return u, extra

    def _filter_mirror(self, k: int, x: Tensor, a_seen: Tensor, weight_seen: Tensor) -> None:
        """``mirror``: filter frame ``k`` flipped left-right with the negated last control, and
        keep both views' recent log-likelihood terms."""
        a, weight, _, _ = self._measure(x.flip(-1))
        if k == 0:
            self._gate_m = self._novelty.alpha_fn(self._calibration) if self.use_alpha else None
        used = []

        def gate(*args):
            used.append(self._gate_m(*args))
            return used[-1]

        u_prev = None if self._u_prev is None else -self._u_prev
        self._state_m = filter_step(self.model.dynamics, None if k == 0 else self._state_m, a,
                                    u_prev, weight, alpha_fn=gate if self._gate_m else None)
        if used:
            weight = used[0].reshape(weight.shape)
        self._remember(1, a, weight, u_prev)
        m = self.mirror_lookahead
        one_step = [float(self._state.log_lik[0]), float(self._state_m.log_lik[0])]
        for view, term in enumerate(one_step):
            self._evidence_1[view] = (self._evidence_1[view] + [term])[-self.mirror_window:]
        if m <= 0:
            return  # the view is chosen on the one-step terms alone
        # both views as a batch of two: (filter state, a_k, u_{k-1}, weight) of the last m + 1
        self._recent = (self._recent + [(_stack_states(self._state, self._state_m),
                                         torch.cat([a_seen, a]),
                                         None if u_prev is None else torch.cat([self._u_prev, u_prev]),
                                         torch.cat([weight_seen, weight]))])[-(m + 1):]
        if k < m:
            return
        # frame k's log-likelihood, predicted open loop from the filter at frame k - m
        s = self._recent[0][0]
        for j, (_, a_j, u_j, w_j) in enumerate(self._recent[1:], 1):
            s = filter_step(self.model.dynamics, s, a_j, u_j,
                            w_j if j == m else torch.zeros_like(w_j))
        terms = s.log_lik.tolist()
        for view, term in enumerate(terms):
            self._evidence[view] = (self._evidence[view] + [term])[-self.mirror_window:]

    @property
    def _mirrored(self) -> bool:
        """Whether the mirrored frames are filtered too: ``mirror``, or a catch with its own."""
        return self.mirror or (self.catch is not None and self.catch.mirror)

    def _remember(self, view: int, a: Tensor, weight: Tensor, u_prev: Optional[Tensor]) -> None:
        """``filter_window`` (or the catch's): keep frame ``k``'s measurement, weight and the
        control before it for view 0 (as seen) or 1 (mirrored)."""
        keep = max([w for w in (self.filter_window,
                                None if self.catch is None else self.catch.filter_window) if w],
                   default=0)
        if keep:
            self._window[view] = (self._window[view] + [(a, weight, u_prev)])[-keep:]

    def _windowed_state(self, view: int, window: int) -> FilterState:
        """The filter re-run over the last ``window`` remembered frames of ``view``, from the
        initial prior (the first frame's control is not used), with the weights the online
        filter gave them."""
        s = None
        for a, weight, u_prev in self._window[view][-window:]:
            s = filter_step(self.model.dynamics, s, a, None if s is None else u_prev, weight)
        return s

    def _plan_states(self) -> tuple[FilterState, Optional[FilterState]]:
        """The filter states plans start from: (as seen, mirrored or ``None``): over the
        catch's window while catching (when it has one), else over ``filter_window``, or the
        online filter's."""
        window = self.filter_window
        if self._catching and self.catch.filter_window is not None:
            window = self.catch.filter_window
        if window is None:
            return self._state, self._state_m
        return (self._windowed_state(0, window),
                self._windowed_state(1, window) if self._mirrored else None)

    def _check_manifold_settings(self) -> None:
        """A clear error for a manifold check set to something it cannot use."""
        for name in ("mirror_manifold_ratio", "mirror_manifold_floor"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) \
                    or not np.isfinite(v) or v < 0:
                raise ValueError(f"MPCPolicy.{name}: expected a finite number >= 0 (0 turns "
                                 f"{'the check' if name.endswith('ratio') else 'the floor'} "
                                 f"off), got {v!r}")
        h = self.mirror_manifold_horizon
        if isinstance(h, bool) or not isinstance(h, (int, np.integer)) or h < 1:
            raise ValueError(f"MPCPolicy.mirror_manifold_horizon: expected an integer >= 1 "
                             f"(frames predicted for the check), got {h!r}")

    def _predicted_reconstruction(self) -> Tensor:
        """``mirror``: ``(2,)``, each view's largest reconstruction error ``L`` (eq. 13) of
        its frames predicted ``mirror_manifold_horizon`` frames ahead at zero control from its
        filter (the frames as seen first), as one batch of two."""
        s = _stack_states(*self._planning)
        u = s.mean.new_zeros(2, self.mirror_manifold_horizon, self.model.config.u_dim)
        r = rollout(self.model.dynamics, s.mean, None, DynamicsState(s.h, s.a), u)
        frames = self.model.decode(r.a_means)  # (2, H, C, h, w)
        return self.model.reconstruction_error(frames).amax(-1)

    def _choose_view(self) -> float:
        """``mirror``: +1 to plan on the frames as seen, -1 on their mirror image, whichever
        the model explains better over the recent frames, unless the chosen view's model is
        heading off the frames it knows (``mirror_manifold_ratio``); the warm start follows
        the view."""
        # the open-loop terms from frame mirror_lookahead on (none with 0), the one-step before
        evidence = self._evidence if self._evidence[0] else self._evidence_1
        gap = sum(evidence[0]) - sum(evidence[1])  # > 0: the frames as seen
        if self._plan_u is not None and abs(gap) <= self.mirror_margin:
            view = self._view  # within the margin: keep the view the last plan used
        else:
            view = 1.0 if gap >= 0 else -1.0
        self._view_rec = None
        if self.mirror_manifold_ratio > 0:
            rec = self._predicted_reconstruction()
            self._view_rec = rec.tolist()
            mine, other = (float(rec[0]), float(rec[1])) if view > 0 else \
                (float(rec[1]), float(rec[0]))
            floor = self.mirror_manifold_floor * (self.L_train or 0.0)
            if mine > self.mirror_manifold_ratio * other and mine > floor:
                view = -view
        if view != self._view and self._plan_u is not None:
            self._plan_u = -self._plan_u  # the previous plan in the new view's controls
            self._plan_z = None
        if view != self._view and self._stashed[0] is not None and self.mirror:
            # both planners plan in the chosen view (a catch-only mirror leaves the main
            # planner, whose plan is stashed, in the frames' own view)
            self._stashed = (-self._stashed[0], None)
        self._view = view
        return view

    def _plan(self, k: int) -> dict:
        """Plan eq. 14 from the current filtered mean; the ``/mpc/plan`` payload."""
        catching = self._update_catch()
        self._planning = self._plan_states()
        if self.mirror or (catching and self.catch.mirror):
            view = self._choose_view()
        else:
            view = self._view = 1.0  # a catch-only mirror: the main planner on the frames
        s = self._planning[0] if view > 0 else self._planning[1]
        z0 = s.mean[0].double().numpy()
        state = DynamicsState(s.h, s.a)
        dtype = self._dtype

        mpc = self._catch_mpc if catching else self.mpc
        measurement = None if catching else self._measurement
        with_C = measurement is not None

        def linearize(z0_: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, ...]:
            out = linearize_batch(z0_, u[None])
            return tuple(x[0] for x in out)

        def linearize_batch(z0_: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, ...]:
            # N plans from the one filtered state (the GRU plugins' torch loop needs the state
            # expanded to the plans' batch; the C kernel would broadcast it)
            n = u.shape[0]
            batch = DynamicsState(*(None if x is None else x.expand(n, *x.shape[1:])
                                    for x in state))
            out = self.model.linearize(torch.as_tensor(z0_, dtype=dtype)[None].expand(n, -1),
                                       batch, torch.as_tensor(u, dtype=dtype),
                                       measurement=with_C)
            return tuple(x.double().numpy() for x in out)

        T = mpc.config.horizon
        if self._plan_u is None:
            u_init, z_shifted = None, np.repeat(z0[None], T + 1, 0)
        else:
            # warm start: the previous plan (solved or fallback) shifted by one plan step
            u_init = np.concatenate([self._plan_u[1:], self._plan_u[-1:]])
            z_shifted = (np.repeat(z0[None], T + 1, 0) if self._plan_z is None else
                         np.concatenate([z0[None], self._plan_z[2:], self._plan_z[-1:]]))
        offset = None if self.offset is None else self.offset.d.copy()
        logged = np.zeros(self.mpc.n) if offset is None else offset
        try:
            plan = mpc.plan(z0, self.z_goal, linearize, u_init, offset=offset,
                            measurement=measurement, linearize_batch=linearize_batch)
        except MPCSolveError as err:
            warnings.warn(f"MPC solve failed at frame {k} ({err}); using the previous plan "
                          "shifted by one step", RuntimeWarning, stacklevel=3)
            self._plan_u = (np.clip(np.zeros((T, self.mpc.m)), self.mpc.lo, self.mpc.hi)
                            if u_init is None else u_init)
            self._plan_z = z_shifted
            # no "cost" key here and no "error" key on success: a topic's JSON schema is
            # inferred from its first message, so a key keeps one type throughout
            return {"step": k, "u": view * self._plan_u, "z": self._plan_z, "converged": False,
                    "iterations": 0, "reason": "solver_error", "error": str(err),
                    "delta_u": [], "statuses": [], "solver_iters": [],
                    "qp_time_s": 0.0, "linearize_time_s": 0.0, "total_time_s": 0.0,
                    "offset": logged.tolist(), "view": view, **self._view_payload(),
                    **self._catch_payload()}
        self._plan_u, self._plan_z = plan.u, plan.z
        return {"step": k, "u": view * plan.u, "z": plan.z, "cost": plan.cost,
                "converged": plan.converged, "iterations": plan.iterations,
                "reason": plan.reason, "delta_u": list(plan.delta_u),
                "statuses": list(plan.statuses), "solver_iters": list(plan.solver_iters),
                "qp_time_s": float(sum(plan.solve_times_s)),
                "linearize_time_s": plan.linearize_time_s, "total_time_s": plan.total_time_s,
                "offset": logged.tolist(), "view": view, **self._view_payload(),
                **self._catch_payload()}

    def _update_catch(self) -> bool:
        """``catch``: whether this plan is the catch planner's, from the distance of the frame
        just seen to the goal frame (with hysteresis); on a change of planner the other's last
        plan becomes the warm start (none on entering the catch: it starts afresh)."""
        if self.catch is None:
            return False
        with torch.inference_mode():
            gate = self._catch_gate.value(self._a_seen.double().numpy())
        self._gate_value = gate
        catching = gate < self.catch.enter if not self._catching else gate <= self.catch.leave
        if catching != self._catching:
            main = (self._plan_u, self._plan_z)
            self._plan_u, self._plan_z = (None, None) if catching else self._stashed
            self._stashed = main if catching else (None, None)
            self._catching = catching
        return catching

    def _catch_payload(self) -> dict:
        if self.catch is None:
            return {}
        return {"mode": "catch" if self._catching else "main", "gate": self._gate_value}

    def _view_payload(self) -> dict:
        """``mirror`` with the manifold check: ``view_rec``, the two views' predicted
        reconstruction errors (as seen, mirrored) that the check compared."""
        return {} if self._view_rec is None else {"view_rec": self._view_rec}


def goal_images(task, goal_state: np.ndarray, frames: int = DEFAULT_GOAL_FRAMES) -> np.ndarray:
    """The goal window: the task rendered at ``goal_state``, ``frames`` times (float32
    ``(frames, C, H, W)``). Resets the task to ``goal_state``; call before an episode starts."""
    if frames < 1:
        raise ValueError(f"goal frames: expected >= 1, got {frames}")
    task.reset(state=np.asarray(goal_state, dtype=np.float64))
    # The scene is static at rest, so one render serves the whole window.
    return np.repeat(task.observe()[None], frames, axis=0)


def _stack_states(*states: FilterState) -> FilterState:
    """The filter states of batch one as one batch (what :func:`filter_step` continues from)."""
    cat = lambda xs: None if xs[0] is None else torch.cat(xs)  # noqa: E731
    return FilterState(cat([s.mean for s in states]), cat([s.cov for s in states]),
                       cat([s.h for s in states]), cat([s.a for s in states]))
