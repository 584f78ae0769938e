"""Every setting of the closed-loop controller in one frozen, validated :class:`ControlConfig`.

A task's settings are its control recipe, ``recipes/control/<task>.py``, which binds a
``ControlConfig`` to ``CONFIG`` (a task without one runs the paper's settings,
``ControlConfig()``). ``lgssm control`` overrides it with ``key=value`` as ``lgssm train``
does, dotted for the nested settings (``planner.horizon=20``, ``catch.enter=7.2``,
``views.mirror=false``); :func:`control_keys` lists every key. A bad value is a ``ValueError``
at construction naming the key and the rule.

numpy only (no torch), so the command line lists the keys at once.
"""
from __future__ import annotations

import dataclasses
import importlib
import importlib.util
import math
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping

import numpy as np

from lgssm_ppl.overrides import apply_overrides, config_keys, parse_overrides
from lgssm_ppl.control.planner.config import MPCConfig

__all__ = ["ControlConfig", "ViewConfig", "CatchConfig", "COSTS", "DEFAULT_COST",
           "DEFAULT_STEPS", "DEFAULT_GOAL_FRAMES", "DEFAULT_CLASSES", "control_recipe",
           "control_keys", "key_help"]

# The planner's cost spaces (lgssm_ppl.control.objective)
COSTS = ("latent", "measurement", "measurement_per_step", "image")
# The measurement a = C_g z at the goal rather than z itself: a learned latent has directions
# the images do not determine, which Q_mpc = I on z steers to chase (docs/design/control-settings.md).
DEFAULT_COST = "measurement"
# Section IV-B: 24 control steps of 0.5 s.
DEFAULT_STEPS = 24
# The goal window: one rendered goal image filtered this many times with zero controls, long
# enough for the filter to settle at the image's stationary mean (docs/design/control-settings.md).
DEFAULT_GOAL_FRAMES = 25
# Occlusion classes (N_o occurrences of D frames) of the experiment: section IV-B varies both
# without listing the values; these span single short to repeated longer occlusions.
DEFAULT_CLASSES = ((1, 1), (1, 2), (2, 1), (2, 2), (3, 2))


def _is_int(v) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, bool)


def _is_number(v) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool) \
        and math.isfinite(v)


def _require(ok: bool, key: str, rule: str, value) -> None:
    if not ok:
        raise ValueError(f"{key}: expected {rule}, got {value!r}")


@dataclass(frozen=True)
class ViewConfig:
    """The mirror policy (:mod:`lgssm_ppl.control.views`).

    Attributes:
        mirror: also filter the frames flipped left-right with negated controls, and plan in
            whichever view the model explains better (mirror-symmetric tasks only).
        window: the last frames whose log-likelihood terms choose the view.
        lookahead: 0 scores each frame by the filter's one-step term; ``m > 0`` by its
            log-likelihood predicted open loop from the filter ``m`` frames before.
        manifold_ratio: the chosen view is left for the other when its zero-control
            prediction decodes to frames the autoencoder reproduces this many times worse
            (largest eq.-13 error); 0 turns the check off.
        manifold_horizon: frames predicted for that check.
        manifold_floor: ... and only when that error is also above this many times the
            training frames' (``L_train``).
    """

    mirror: bool = False
    window: int = 4
    lookahead: int = 3
    manifold_ratio: float = 4.0
    manifold_horizon: int = 10
    manifold_floor: float = 10.0

    def __post_init__(self):
        _require(isinstance(self.mirror, bool), "views.mirror", "true or false", self.mirror)
        _require(_is_int(self.window) and self.window >= 1, "views.window",
                 "an integer >= 1 (frames)", self.window)
        _require(_is_int(self.lookahead) and self.lookahead >= 0, "views.lookahead",
                 "an integer >= 0 (0: the one-step terms)", self.lookahead)
        for name, what in (("manifold_ratio", "the check"), ("manifold_floor", "the floor")):
            v = getattr(self, name)
            _require(_is_number(v) and v >= 0, f"views.{name}",
                     f"a finite number >= 0 (0 turns {what} off)", v)
        _require(_is_int(self.manifold_horizon) and self.manifold_horizon >= 1,
                 "views.manifold_horizon", "an integer >= 1 (frames predicted for the check)",
                 self.manifold_horizon)


@dataclass(frozen=True)
class CatchConfig:
    """The catch (:mod:`lgssm_ppl.control.switching`): a second planner, on the measurement
    cost at the goal's ``C_g``, takes over while the frame just seen is within ``enter`` of the
    goal frame and hands back beyond ``leave`` (blurred image distances at scale 1000).

    Attributes:
        enabled: whether the catch runs.
        enter, leave: the distances that start and stop it (``leave >= enter``).
        filter_window: its plans start from the filter over the last this many frames
            (``None``: as the main planner's).
        planner: its :class:`MPCConfig` (a scalar ``Q_mpc``; bounds ``±inf``: the main
            planner's, and no others).
    """

    enabled: bool = False
    enter: float | None = None
    leave: float | None = None
    filter_window: int | None = None
    planner: MPCConfig = field(default_factory=MPCConfig)

    def __post_init__(self):
        _require(isinstance(self.enabled, bool), "catch.enabled", "true or false", self.enabled)
        for name in ("enter", "leave"):
            v = getattr(self, name)
            _require((v is None and not self.enabled) or (_is_number(v) and v > 0),
                     f"catch.{name}", "a positive number (a blurred image distance to the goal "
                     "frame)" + ("" if self.enabled else " or none"), v)
        if self.enter is not None and self.leave is not None:
            _require(self.leave >= self.enter, "catch.leave",
                     f"a distance >= catch.enter ({self.enter}), or the planners would "
                     "alternate every frame", self.leave)
        w = self.filter_window
        _require(w is None or (_is_int(w) and w >= 1), "catch.filter_window",
                 "none or an integer >= 1", w)
        _require(isinstance(self.planner, MPCConfig), "catch.planner", "an MPCConfig",
                 self.planner)
        _require(np.ndim(self.planner.Q_mpc) == 0, "catch.planner.Q_mpc",
                 "a scalar (it weighs the measurement)", self.planner.Q_mpc)


@dataclass(frozen=True)
class ControlConfig:
    """The closed-loop controller's settings.

    Attributes:
        planner: the main planner's :class:`MPCConfig` (bounds ``±inf``: the task's).
        cost: ``"latent"`` (eq. 14 on ``z - z_g``), ``"measurement"`` (on ``C_g (z - z_g)``
            at the goal's measurement matrix), ``"measurement_per_step"`` (the model's
            ``C_k z_k`` along the plan against the goal's measurement) or ``"image"`` (the
            blurred decoded frame against the blurred goal frame; a scalar ``Q_mpc``).
        history: frames filtered before the first plan, ``T_i`` (``None``: the task's free
            lead-in frames + 1).
        goal_frames: goal images filtered with zero controls for the goal latent, ``T_g``.
        filter_window: plans start from the filter re-run over the last this many frames
            (``None``: the online filter over every frame, as the paper).
        views: the mirror policy, :class:`ViewConfig`.
        catch: the catch, :class:`CatchConfig`.
    """

    planner: MPCConfig = field(default_factory=MPCConfig)
    cost: str = DEFAULT_COST
    history: int | None = None
    goal_frames: int = DEFAULT_GOAL_FRAMES
    filter_window: int | None = None
    views: ViewConfig = field(default_factory=ViewConfig)
    catch: CatchConfig = field(default_factory=CatchConfig)

    def __post_init__(self):
        _require(isinstance(self.planner, MPCConfig), "planner", "an MPCConfig", self.planner)
        _require(self.cost in COSTS, "cost", f"one of {', '.join(COSTS)}", self.cost)
        _require(self.history is None or (_is_int(self.history) and self.history >= 1),
                 "history", "none (the task's lead-in + 1) or an integer >= 1", self.history)
        _require(_is_int(self.goal_frames) and self.goal_frames >= 1, "goal_frames",
                 "an integer >= 1", self.goal_frames)
        w = self.filter_window
        _require(w is None or (_is_int(w) and w >= 1), "filter_window",
                 "none (every frame) or an integer >= 1 (frames re-filtered before a plan)", w)
        _require(isinstance(self.views, ViewConfig), "views", "a ViewConfig", self.views)
        _require(isinstance(self.catch, CatchConfig), "catch", "a CatchConfig", self.catch)
        if self.cost == "image":
            _require(np.ndim(self.planner.Q_mpc) == 0, "planner.Q_mpc",
                     "a scalar with cost=image (it scales the image distance)",
                     self.planner.Q_mpc)
        if self.views.mirror:
            for name in ("u_min", "u_max"):
                v = getattr(self.planner, name)
                _require(np.all(np.isinf(v)) or np.allclose(self.planner.u_min,
                                                            np.negative(self.planner.u_max)),
                         f"planner.{name}", "bounds symmetric about 0 with views.mirror=true "
                         "(a mirrored plan's controls are negated)", v)

    def override(self, overrides: Iterable[str] | Mapping[str, Any]) -> "ControlConfig":
        """A copy with ``key=value`` overrides applied (strings parsed as the field's type),
        each nested setting validated again; errors name the key."""
        if not isinstance(overrides, Mapping):
            overrides = parse_overrides(overrides)
        config = self
        # one nested settings block at a time, so that its error names the key's block
        groups: dict[str, dict[str, Any]] = {}
        for key, value in overrides.items():
            groups.setdefault(key.rpartition(".")[0], {})[key] = value
        for block, items in groups.items():
            try:
                config = apply_overrides(config, items)
            except ValueError as err:
                prefix = f"{block}." if block else ""
                raise ValueError(str(err).replace("MPCConfig.", prefix)) from None
        return config

    def for_task(self, task) -> "ControlConfig":
        """The settings a run on ``task`` uses: ``±inf`` bounds replaced by the task's (the
        catch's by the main planner's) and ``history=None`` by its lead-in frames + 1."""
        lo, hi = task.action_low, task.action_high
        planner = dataclasses.replace(self.planner, u_min=_bound(self.planner.u_min, lo),
                                      u_max=_bound(self.planner.u_max, hi))
        catch = self.catch
        catch = dataclasses.replace(catch, planner=dataclasses.replace(
            catch.planner, u_min=_bound(catch.planner.u_min, planner.u_min),
            u_max=_bound(catch.planner.u_max, planner.u_max)))
        history = self.history if self.history is not None else task.lead_in_frames + 1
        return dataclasses.replace(self, planner=planner, catch=catch, history=int(history))

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _bound(value, fallback):
    """A bound setting with its infinite entries replaced by ``fallback``'s."""
    if np.ndim(value) == 0 and math.isinf(value):
        return np.asarray(fallback, dtype=float).tolist() if np.ndim(fallback) else fallback
    v = np.asarray(value, dtype=float)
    if not np.isinf(v).any():
        return value
    return np.where(np.isinf(v), np.broadcast_to(np.asarray(fallback, float), v.shape), v).tolist()


def control_recipe(task_name: str) -> ControlConfig:
    """The ``CONFIG`` of the control recipe of ``task_name`` (``recipes/control/<task>.py``), or
    ``ControlConfig()`` (the paper's settings) for a task without one. A prefixed name's file
    has ``_`` for what a module name cannot hold (``dmc:cartpole-swingup``:
    ``recipes/control/dmc_cartpole_swingup.py``)."""
    module = "".join(c if c.isalnum() or c == "_" else "_" for c in task_name)
    name = f"lgssm_ppl.recipes.control.{module}"
    if not module.isidentifier() or importlib.util.find_spec(name) is None:
        return ControlConfig()
    config = getattr(importlib.import_module(name), "CONFIG", None)
    if not isinstance(config, ControlConfig):
        raise ValueError(f"control recipe {name} must define CONFIG = ControlConfig(...), found "
                         f"{type(config).__name__}")
    return config


def control_keys(config: ControlConfig | None = None) -> dict[str, Any]:
    """Every ``key=value`` key of a :class:`ControlConfig` as ``{"dotted.key": type}``."""
    return config_keys(ControlConfig() if config is None else config)


_HELP = {
    "planner": "the main planner (bounds inf: the task's)",
    "catch.planner": "the catch's planner (bounds inf: the main planner's)",
    "horizon": "plan steps T", "Q_mpc": "state (or measurement) weight",
    "R_mpc": "control weight", "u_min": "lower control bound (-inf: the task's)",
    "u_max": "upper control bound (inf: the task's)",
    "catch.planner.u_min": "lower control bound (-inf: the main planner's, the only one taken)",
    "catch.planner.u_max": "upper control bound (inf: the main planner's, the only one taken)",
    "max_iters": "cap on re-linearisation rounds", "tol": "step below which a plan converged",
    "backend": "QP backend: osqp or cvxpy",
    "action_repeat": "environment steps a plan step holds its control",
    "eps_abs": "OSQP absolute tolerance", "eps_rel": "OSQP relative tolerance",
    "polish": "OSQP polishing", "solver_max_iter": "OSQP iteration cap",
    "initial_plans": "initial plans, the cheapest kept (1-6)",
    "switch_periods": "more bang-bang initial plans, one per period (plan steps)",
    "rank": "rank initial plans by: cost (the whole plan's) or closest (approach to the goal)",
    "score_stride": "rank initial plans on every n-th plan step",
    "ls_steps": "step halvings per line-search round",
    "cost_rtol": "relative cost decrease below which a plan converged",
    "cost": f"planner cost: {', '.join(COSTS)}",
    "history": "frames filtered before the first plan (none: lead-in + 1)",
    "goal_frames": "goal images filtered for the goal latent",
    "filter_window": "plan from the filter over the last W frames (none: every frame)",
    "views.mirror": "plan in the frames' view or their mirror image's",
    "views.window": "frames whose log-likelihoods choose the view",
    "views.lookahead": "frames the view's log-likelihoods are predicted ahead (0: one step)",
    "views.manifold_ratio": "leave a view predicting frames this many times worse (0: off)",
    "views.manifold_horizon": "frames predicted for that check",
    "views.manifold_floor": "... and worse than this many times L_train",
    "catch.enabled": "hand the plan to a balancing planner near the goal frame",
    "catch.enter": "blurred image distance that starts the catch",
    "catch.leave": "blurred image distance that stops it",
    "catch.filter_window": "catch plans from the filter over the last W frames (none: main's)",
}


def key_help(key: str) -> str:
    """One line on the setting ``key`` (the most specific entry of the help table)."""
    head, _, leaf = key.rpartition(".")
    for candidate in (key, leaf if head in ("planner", "catch.planner") else None):
        if candidate in _HELP:
            return _HELP[candidate]
    raise KeyError(key)
