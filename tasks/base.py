"""The task interface shared by data collection and closed-loop control.

A task is a MuJoCo simulation seen through one fixed camera as a 64x64 grayscale image. Step
semantics: frame ``x_k`` is observed, then ``u_k`` is applied for ``control_period`` seconds,
giving ``x_{k+1}``; an episode of ``T`` frames has ``T - 1`` actions. The ground-truth state is
for evaluation only; the model never sees it.

Implementations register themselves with ``@TASKS.register("name")`` (``lgssm_ppl.plugins``)
or through the ``lgssm_ppl.tasks`` entry point, and are created with ``TASKS.create("pendulum")``.

Everything the library reads of a task is declared on :class:`Task`: its state's coordinates
(:class:`Coordinate`: name, unit, whether it wraps, whether it is a position), what the state
probe of ``lgssm evaluate`` reads (:class:`ProbeSpec`), what a control report scores
(:class:`ControlReport`), its timing, and the optional capabilities as methods with documented
defaults. The docs' guide "Your own system" walks through a task in its own package.
"""
from __future__ import annotations

import abc
import math
import warnings
from dataclasses import asdict, dataclass
from typing import Callable, Optional

import numpy as np

__all__ = ["Task", "Coordinate", "ProbeSpec", "ControlReport", "CONTROL_KINDS", "logged_coordinates",
           "ActionClipWarning", "require_mirror_symmetric", "GrayRenderer", "LUMA", "unit_frames", "check_action",
           "gaussian_exploration"]

# ITU-R BT.601 luma weights: RGB -> grayscale.
LUMA = np.array([0.299, 0.587, 0.114], dtype=np.float32)


def unit_frames(frames) -> np.ndarray:
    """uint8 frames ``(..., H, W)`` as the model sees them: float32 ``(..., 1, H, W)`` in [0, 1]."""
    return (np.asarray(frames, dtype=np.float32) / 255.0)[..., None, :, :]


class GrayRenderer:
    """One ``mujoco.Renderer`` built once and reused by a task, with shadows, reflections and the
    skybox off; :meth:`render` gives a uint8 ``(H, W)`` grayscale frame (BT.601 luma).

    A frame then costs well under a millisecond (a fresh ``physics.render()`` per frame with
    default settings costs ~20 ms). Set ``model.vis.quality.offsamples`` before building it:
    multi-sampling is read when the framebuffer is made.
    """

    def __init__(self, model, size: int):
        import mujoco

        from lgssm_ppl.tasks.gl import start_renderer

        self._renderer = start_renderer(model, size, size)
        for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION,
                     mujoco.mjtRndFlag.mjRND_SKYBOX):
            self._renderer.scene.flags[flag] = 0
        self._rgb = np.empty((size, size, 3), dtype=np.uint8)

    def render(self, data, camera, scene_option=None) -> np.ndarray:
        """``data`` seen by ``camera`` (an id, a name or an ``MjvCamera``) as uint8 ``(H, W)``."""
        self._renderer.update_scene(data, camera, scene_option)
        self._renderer.render(out=self._rgb)
        return np.rint(self._rgb @ LUMA).astype(np.uint8)

    def close(self) -> None:
        self._renderer.close()


class ActionClipWarning(UserWarning):
    """A control outside the task's bounds was clipped to them."""


def _is_int(value) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


def _is_number(value) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)


@dataclass(frozen=True)
class Coordinate:
    """One entry of a task's ground-truth state (:meth:`Task.state`).

    Attributes:
        name: its name, unique in the task (``"angle"``); logged as the ``/state`` entry's name.
        unit: its unit as tables print it (``"rad"``, ``"m"``, ``"rad/s"``, ``"m/s"``).
        periodic: an angle on the circle, reported wrapped to ``[-pi, pi)``; an error across
            the wrap is taken the short way round (the pendulum's unlimited hinge).
        position: a configuration entry: part of ``q`` in the tracking cost
            ``sum_k ||q_goal - q_k||^2`` and of a goal given as positions only (``--goal``);
            false for a rate (a velocity).
    """

    name: str
    unit: str
    periodic: bool = False
    position: bool = True

    def __post_init__(self):
        if not (isinstance(self.name, str) and self.name.isidentifier()):
            raise ValueError(f"Coordinate name: expected an identifier such as 'angle', got "
                             f"{self.name!r}")
        if not (isinstance(self.unit, str) and self.unit.strip()):
            raise ValueError(f"Coordinate {self.name!r}: unit expected a non-empty string such "
                             f"as 'rad' or 'm', got {self.unit!r}")
        for key in ("periodic", "position"):
            if not isinstance(getattr(self, key), bool):
                raise ValueError(f"Coordinate {self.name!r}: {key} expected True or False, got "
                                 f"{getattr(self, key)!r}")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class ProbeSpec:
    """What the state probe of ``lgssm evaluate`` reads from a single frame, and when a
    predicted frame counts as within tolerance.

    Attributes:
        reads: names of the coordinates one frame shows (positions; a velocity needs two
            frames).
        tolerance: per coordinate of ``reads``, in its unit: the error at which a frame is
            still "within".
        label: what the probe's error measures, for table labels (``"angle"``, the UR10's
            ``"joint"``); empty: the coordinate's name, or "mean" and the names.

    A frame's error is the mean absolute error over ``reads`` (wrapped ones the short way
    round) in their unit when they share one unit and one tolerance, and the mean of each
    coordinate's error divided by its tolerance otherwise (unit "tolerances", 1 = at
    tolerance). Either way a frame is within when its error is at most the tolerance.
    """

    reads: tuple
    tolerance: tuple
    label: str = ""

    def __post_init__(self):
        if not (isinstance(self.reads, tuple) and self.reads
                and all(isinstance(n, str) for n in self.reads)
                and len(set(self.reads)) == len(self.reads)):
            raise ValueError(f"ProbeSpec reads: expected a non-empty tuple of distinct coordinate "
                             f"names, got {self.reads!r}")
        if not (isinstance(self.tolerance, tuple) and len(self.tolerance) == len(self.reads)
                and all(_is_number(t) and 0 < float(t) < math.inf for t in self.tolerance)):
            raise ValueError(f"ProbeSpec tolerance: expected one positive number per coordinate "
                             f"of reads {self.reads!r}, got {self.tolerance!r}")
        if not isinstance(self.label, str):
            raise ValueError(f"ProbeSpec label: expected a string, got {self.label!r}")


# what ``lgssm control`` summarises beyond the tracking cost: to upright and held there from
# starts it can recover ("balance"), from anywhere ("swingup"), to a configuration ("reach")
CONTROL_KINDS = (None, "balance", "swingup", "reach")


@dataclass(frozen=True)
class ControlReport:
    """What the report of ``lgssm control`` scores besides the tracking cost to the goal
    (:meth:`Task.goal_state`).

    Attributes:
        kind: one of :data:`CONTROL_KINDS`. ``"balance"`` and ``"swingup"`` add the upright
            measures (share of frames within pi/6 and 8 degrees of the goal's ``angle``, falls
            past pi/2) and a figure of the angle; ``"swingup"`` also the return.
        angle: the periodic coordinate that is the pole's angle (needed by ``"balance"`` and
            ``"swingup"``; ``None`` otherwise).
        reward: one line saying what :meth:`Task.step_reward` counts, as the return's label
            (``"physics steps within 8 deg of upright"``); ``None`` for a task without a reward.
    """

    kind: Optional[str] = None
    angle: Optional[str] = None
    reward: Optional[str] = None

    def __post_init__(self):
        if self.kind not in CONTROL_KINDS:
            raise ValueError(f"ControlReport kind: expected one of "
                             f"{', '.join(map(repr, CONTROL_KINDS))}, got {self.kind!r}")
        if self.kind in ("balance", "swingup") and not isinstance(self.angle, str):
            raise ValueError(f"ControlReport kind {self.kind!r} scores an angle: set angle to "
                             f"the name of the pole's periodic coordinate")
        if self.angle is not None and not isinstance(self.angle, str):
            raise ValueError(f"ControlReport angle: expected a coordinate name or None, got "
                             f"{self.angle!r}")
        if self.reward is not None and not (isinstance(self.reward, str) and self.reward.strip()):
            raise ValueError(f"ControlReport reward: expected a one-line description or None, "
                             f"got {self.reward!r}")


class Task(abc.ABC):
    """A simulated system with image observations.

    A task declares, as class attributes (readable without building it, from
    ``TASKS.get(name)``), everything evaluation and control read of it. :meth:`check_declarations`
    checks them when a task is built; an undeclared or ill-typed one is a ``ValueError`` naming
    the task and the attribute.

    Required (no default):
        name: registry name (``"pendulum"``).
        action_dim: ``Du``.
        coordinates: the ground-truth state, one :class:`Coordinate` per entry of
            :meth:`state` (name, unit, periodic, position); ``state_names`` is derived.
        control_period: seconds of simulated time per :meth:`step`.
        substeps: simulator steps per :meth:`step`; a return (:meth:`step_reward` summed over
            an episode) adds at most one per simulator step (dm-control's rewards lie in
            [0, 1]), so ``steps * substeps`` is the most an episode can score.
        episode_length: default number of frames per collected episode.

    With defaults:
        image_shape: ``(C, H, W)`` of :meth:`observe`, ``(1, 64, 64)``; set from ``image_size``.
        evaluation_horizon: frames ``lgssm evaluate`` predicts by default (20, the paper's
            fig. 4; a task with short episodes sets less).
        probe: what the state probe of ``lgssm evaluate`` reads (:class:`ProbeSpec`); ``None``:
            the task has none, and the skill evaluation says so.
        control: what ``lgssm control``'s report scores (:class:`ControlReport`); default: the
            tracking cost only.
        control_task, experiment_task: the registered task ``lgssm control --task NAME`` runs
            instead of this one, and the one its ``--experiment`` runs (``None``: this one;
            ``experiment_task`` ``None``: ``control_task``'s). The plain pendulum runs
            ``pendulum_swingup`` and its experiment ``pendulum_balance``.
        lead_in_frames: frames an episode runs free (zero control) before its drawn start is
            reached; ``lgssm control`` plans first after them (0: from the first frame).
        torque_limit: the control's bound where a task option changes it (the pendulum's
            ``torque_limit``): the class attribute is the value without the option, an instance
            holds its own; ``lgssm control`` refuses a model trained on data collected with
            another. ``None``: no such option.
        mirror_symmetric: whether the left-right mirror image of an episode (every frame
            flipped along its width, every control negated) is itself an episode of the task:
            physics and camera symmetric about the image's middle column. It lets training
            mirror windows (``train.mirror``); false unless a task shows it (a test renders
            and simulates the mirrored state).
        observation_task: the task whose frames and physics this one shares, so that a model
            trained on either serves both (``pendulum_balance``: ``"pendulum"``); ``None``:
            its own.

    Methods with defaults: :meth:`step_reward` (none), :meth:`warnings` (none),
    :meth:`recoverable` (cannot tell), :meth:`start_configurations` (random starts),
    :meth:`trial_starts` (an error naming the task).

    The controller's settings for a task are its control recipe,
    ``recipes/control/<task>.py`` (:mod:`lgssm_ppl.control.config`); a task without one gets
    the paper's settings.
    """

    name: str
    action_dim: int
    coordinates: tuple
    control_period: float
    substeps: int
    episode_length: int
    image_shape: tuple[int, int, int] = (1, 64, 64)
    evaluation_horizon: int = 20
    probe: Optional[ProbeSpec] = None
    control: ControlReport = ControlReport()
    control_task: Optional[str] = None
    experiment_task: Optional[str] = None
    lead_in_frames: int = 0
    torque_limit: Optional[float] = None
    mirror_symmetric: bool = False
    observation_task: Optional[str] = None

    @property
    def state_names(self) -> tuple[str, ...]:
        """The names of the ground-truth entries of :meth:`state` (from ``coordinates``)."""
        return tuple(c.name for c in self.coordinates)

    @classmethod
    def check_declarations(cls, task=None) -> None:
        """A ``ValueError`` naming the task and the attribute unless every declaration of the
        contract is set and well-typed (``task``: an instance to check, default the class)."""
        t = cls if task is None else task
        name = t.name if hasattr(t, "name") else cls.__name__

        def fail(what: str) -> None:
            raise ValueError(f"task {name!r} ({cls.__module__}.{cls.__qualname__}): {what}; "
                             "see the Task docstring (lgssm_ppl.tasks.base) or the guide "
                             "'Your own system'")

        for key in ("name", "action_dim", "coordinates", "control_period", "substeps",
                    "episode_length"):
            if not hasattr(t, key):
                fail(f"declares no {key} (required)")
        if not (isinstance(name, str) and name):
            fail(f"name: expected a non-empty string, got {name!r}")
        if any("state_names" in vars(b) for b in cls.__mro__ if b is not Task):
            fail("sets state_names; declare coordinates (Coordinate(name, unit, ...)) instead: "
                 "state_names is derived from them")
        coords = t.coordinates
        if not (isinstance(coords, tuple) and coords and all(isinstance(c, Coordinate) for c in coords)):
            fail(f"coordinates: expected a non-empty tuple of Coordinate, got {coords!r}")
        names = [c.name for c in coords]
        if len(set(names)) != len(names):
            fail(f"coordinates: names must be distinct, got {names}")
        if not (_is_int(t.action_dim) and t.action_dim >= 1):
            fail(f"action_dim: expected an integer >= 1, got {t.action_dim!r}")
        if not (_is_number(t.control_period) and 0 < t.control_period < math.inf):
            fail(f"control_period: expected seconds > 0, got {t.control_period!r}")
        for key, low in (("substeps", 1), ("episode_length", 2), ("evaluation_horizon", 1),
                         ("lead_in_frames", 0)):
            value = getattr(t, key)
            if not (_is_int(value) and value >= low):
                fail(f"{key}: expected an integer >= {low}, got {value!r}")
        if t.probe is not None:
            if not isinstance(t.probe, ProbeSpec):
                fail(f"probe: expected a ProbeSpec or None, got {t.probe!r}")
            unknown = [n for n in t.probe.reads if n not in names]
            if unknown:
                fail(f"probe reads {unknown}, not among the coordinates {names}")
        if not isinstance(t.control, ControlReport):
            fail(f"control: expected a ControlReport, got {t.control!r}")
        if t.control.angle is not None:
            angle = dict(zip(names, coords)).get(t.control.angle)
            if angle is None or not angle.periodic:
                fail(f"control.angle {t.control.angle!r}: expected a periodic coordinate among "
                     f"{names}")
        for key in ("control_task", "experiment_task", "observation_task"):
            value = getattr(t, key)
            if value is not None and not (isinstance(value, str) and value):
                fail(f"{key}: expected a registered task's name or None, got {value!r}")
        if t.torque_limit is not None and not (_is_number(t.torque_limit) and t.torque_limit > 0):
            fail(f"torque_limit: expected a bound > 0 or None, got {t.torque_limit!r}")
        if not isinstance(t.mirror_symmetric, bool):
            fail(f"mirror_symmetric: expected True or False, got {t.mirror_symmetric!r}")

    def __init__(self, image_size: int = 64, **options):
        """Build the simulation and one reused renderer with cheap settings.

        Args:
            image_size: side ``H = W`` of the rendered square image in pixels.
            **options: task-specific options; an unknown one is a ``ValueError``.
        """
        type(self).check_declarations(self)
        if not isinstance(image_size, (int, np.integer)) or image_size < 8:
            raise ValueError(f"image_size must be an integer >= 8, got {image_size!r}")
        if options:
            raise ValueError(
                f"unknown option(s) for task {self.name!r}: {', '.join(sorted(options))}"
            )
        self.image_shape = (1, int(image_size), int(image_size))

    @abc.abstractmethod
    def reset(self, seed: int | None = None, state: np.ndarray | None = None) -> None:
        """Start an episode: a random start drawn from ``seed``, or the given ground-truth state.

        Args:
            seed: seed of the random initial configuration (ignored when ``state`` is given).
            state: float ``(len(state_names),)`` configuration to start from (e.g. a goal).
        """

    @abc.abstractmethod
    def step(self, u: np.ndarray) -> None:
        """Apply control ``u`` (``(Du,)`` float) for ``control_period`` seconds.

        A control outside ``[action_low, action_high]`` is clipped with an
        :class:`ActionClipWarning` (see :func:`check_action`).
        """

    def step_reward(self) -> float | None:
        """The task's own reward summed over the physics steps of the last :meth:`step` (e.g.
        dm-control's for the pendulum), or None for a task without one."""
        return None

    @abc.abstractmethod
    def render(self) -> np.ndarray:
        """The current camera image, uint8 ``(H, W)`` grayscale (``mono8``)."""

    def observe(self) -> np.ndarray:
        """The current image as the model sees it: float32 ``(1, H, W)`` in [0, 1]."""
        return unit_frames(self.render())

    @abc.abstractmethod
    def state(self) -> np.ndarray:
        """Ground truth, float64 ``(len(state_names),)``; for evaluation only."""

    # Subclasses set the bounds ``self._low`` and ``self._high`` (float64 ``(Du,)``) in __init__.
    _low: np.ndarray
    _high: np.ndarray

    @property
    def action_low(self) -> np.ndarray:
        """Lower control bound, float64 ``(Du,)`` (a copy)."""
        return self._low.copy()

    @property
    def action_high(self) -> np.ndarray:
        """Upper control bound, float64 ``(Du,)`` (a copy)."""
        return self._high.copy()

    @abc.abstractmethod
    def exploration_policy(self, rng: np.random.Generator) -> Callable[[int], np.ndarray]:
        """The paper's exploration: zero-mean Gaussian controls held for 3 steps (section IV).

        Returns:
            ``f(k) -> u_k``, float64 ``(Du,)`` within the bounds, for steps ``k = 0, 1, ...``
            called in increasing order.
        """

    @abc.abstractmethod
    def goal_state(self) -> np.ndarray:
        """A default goal configuration for control, accepted by ``reset(state=...)``."""

    def warnings(self) -> dict[str, int]:
        """Simulator warnings raised since the last reset, by name (default: none)."""
        return {}

    def recoverable(self, state) -> bool | None:
        """Whether a controller can still reach and hold the goal from ``state`` (the
        pendulum: inside the set a bounded torque can balance); ``lgssm control`` marks an
        episode whose start is not as infeasible. Default ``None``: the task cannot tell."""
        return None

    def start_configurations(self) -> np.ndarray | None:
        """Fixed start states ``(N, Ds)`` for control trials (the UR10's six, section IV-B):
        ``lgssm control`` runs episode ``i`` from start ``i mod N`` and its experiment every
        one. Default ``None``: episodes start at random from their seeds."""
        return None

    def trial_starts(self, n: int, seed: int = 0) -> np.ndarray:
        """``n`` start states ``(n, Ds)`` for the paired experiment of ``lgssm control
        --experiment`` on a task without :meth:`start_configurations`, the same for the same
        seed. Default: a ``ValueError`` naming the task (it has none)."""
        raise ValueError(
            f"task {self.name!r} has neither start_configurations() nor trial_starts(n, seed): "
            "the experiment needs start states; pass trials, or define one of them")

    def scene(self, additions: tuple = ()):
        """The task's MuJoCo scene for perturbations rendered in it, with ``additions``
        (:class:`~lgssm_ppl.tasks.scene.view.SceneAddition`) compiled into its model (a
        rebuild, before an episode's reset): a :class:`~lgssm_ppl.tasks.scene.view.SceneView`.
        Default: a ``ValueError`` naming the task (it renders no MuJoCo scene)."""
        raise ValueError(f"task {self.name!r} has no MuJoCo scene to render perturbations in "
                         "(Task.scene); use an image corruption (e.g. kind=obstruction) instead")

    def close(self) -> None:
        """Release the renderer (the task is unusable afterwards)."""
        renderer = getattr(self, "_renderer", None)
        if renderer is not None:
            renderer.close()
            self._renderer = None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def logged_coordinates(metadata: dict) -> tuple[Coordinate, ...]:
    """The ``/state`` coordinates an episode log's metadata records (``state_coordinates``),
    or, for a log that does not record them, its registered task's (``metadata["task"]``)."""
    coords = metadata.get("state_coordinates")
    if coords is None:
        from lgssm_ppl.plugins import TASKS

        return tuple(TASKS.get(str(metadata.get("task"))).coordinates)
    if not (isinstance(coords, list) and all(isinstance(c, dict) for c in coords)):
        raise ValueError(f"episode metadata state_coordinates: expected a list of "
                         f"{{name, unit, periodic, position}} objects, got {coords!r}")
    return tuple(Coordinate(**c) for c in coords)


def require_mirror_symmetric(task, what: str, subject: str | None = None,
                             fix: str | None = None) -> None:
    """A ``ValueError`` unless ``task`` (a task, its class, or its registry name) says that
    its mirror image is an episode of it (``Task.mirror_symmetric``). ``what`` names the
    option asking ("train.mirror=true"), ``subject`` how the message names the task, ``fix``
    what to do instead (default: drop the option)."""
    from lgssm_ppl.plugins import TASKS

    cls = TASKS.get(task) if isinstance(task, str) else task
    if not cls.mirror_symmetric:
        name = task if isinstance(task, str) else cls.name
        raise ValueError(f"{what} needs a task whose mirror image (frames flipped left-right, "
                         f"controls negated) is an episode of it; "
                         f"{subject or f'task {name!r}'} does not say so (mirror_symmetric is "
                         f"false): {fix or f'run without {what}'}")


def check_action(task: Task, u) -> np.ndarray:
    """``u`` as float64 ``(Du,)`` clipped to the task's bounds, warning when it was clipped.

    Raises:
        ValueError: ``u`` has the wrong shape or is not finite.
    """
    u = np.asarray(u, dtype=np.float64)
    if u.shape != (task.action_dim,):
        raise ValueError(
            f"task {task.name!r} expects a control of shape ({task.action_dim},), got {u.shape}"
        )
    if not np.all(np.isfinite(u)):
        raise ValueError(f"task {task.name!r} got a non-finite control {u.tolist()}")
    clipped = np.clip(u, task.action_low, task.action_high)
    if not np.array_equal(clipped, u):
        warnings.warn(
            f"task {task.name!r}: control {u.tolist()} clipped to "
            f"[{task.action_low.tolist()}, {task.action_high.tolist()}]",
            ActionClipWarning,
            stacklevel=3,
        )
    return clipped


def gaussian_exploration(
    rng: np.random.Generator,
    std: np.ndarray,
    low: np.ndarray,
    high: np.ndarray,
    repeat: int = 3,
    rest: float = 0.0,
) -> Callable[[int], np.ndarray]:
    """Zero-mean Gaussian controls ``u ~ N(0, diag(std²))``, each held for ``repeat`` steps.

    Draws are clipped to ``[low, high]`` (the clip is the policy's choice, not an error). With
    ``rest > 0`` a block is all zeros with probability ``rest`` instead, so the data show what
    zero control does (the regime a controller is in at its goal).

    Args:
        rng: source of the draws; the sequence is a function of its state only.
        std, low, high: float ``(Du,)``.
        repeat: steps each draw is held (the paper's action repeat, 3).
        rest: probability in ``[0, 1)`` that a block is zero (0: the paper's exploration; the
            draws are then the same as without the option).

    Returns:
        ``f(k) -> u_k`` float64 ``(Du,)``; ``k`` must not decrease between calls.
    """
    std, low, high = (np.asarray(v, dtype=np.float64) for v in (std, low, high))
    if repeat < 1:
        raise ValueError(f"action repeat must be >= 1, got {repeat}")
    if not 0.0 <= rest < 1.0:
        raise ValueError(f"rest: expected a probability in [0, 1), got {rest!r}")
    held = {"block": -1, "u": np.zeros_like(std)}

    def policy(k: int) -> np.ndarray:
        block = k // repeat
        if block < held["block"]:
            raise ValueError(f"exploration steps must not go back: got k={k} after block {held['block']}")
        while held["block"] < block:  # draw skipped blocks too, so u_k depends only on k
            held["u"] = np.clip(rng.normal(0.0, std), low, high)
            if rest > 0.0 and rng.random() < rest:
                held["u"] = np.clip(np.zeros_like(std), low, high)
            held["block"] += 1
        return held["u"].copy()

    return policy
