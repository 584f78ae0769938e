"""Any Gymnasium environment with ``rgb_array`` rendering and a ``Box`` action space as a task by
name: ``gym:ENV_ID`` (``gym:Pendulum-v1``, the paper's own pendulum experiment, ±2 N m).

The environment is ``gymnasium.make(ENV_ID, render_mode="rgb_array")``, reset with the
episode's seed and stepped with the task's controls; one task step holds the control for
``action_repeat`` environment steps (default 1) and logs their summed reward. An episode runs
on through the environment's own termination and truncation, as long as asked. Frames are the
environment's ``render()`` area-resized to ``image_size`` (PIL's box filter), in BT.601 gray
(MuJoCo environments render at that size directly).

The ground truth is the physics state where the environment exposes it, else its observation:

* Gymnasium's pendulum: ``env.unwrapped.state`` = ``(theta, thetadot)``, theta 0 upright and
  wrapped to [-π, π); Gymnasium's continuous mountain car: ``(position, velocity)``. Both are set
  through ``env.unwrapped.state``, so a control goal can be a state (the pendulum's default:
  upright at rest).
* A MuJoCo environment (one with ``model``, ``data`` and ``set_state``): ``(qpos, qvel)``
  named after its joints (:mod:`lgssm_ppl.tasks.joints`), set with ``set_state``.
* Any other: the observation vector (``obs_0``, ...), which cannot be set: such a task has no
  default goal state and no state probe.
"""
from __future__ import annotations

import difflib
import math
import os

import numpy as np

from lgssm_ppl.plugins import UnknownPluginError
from lgssm_ppl.tasks.base import (LUMA, ControlReport, Coordinate, ProbeSpec, Task, check_action,
                                  gaussian_exploration)
from lgssm_ppl.tasks.joints import probe_tolerance, state_coordinates, wrap_periodic

__all__ = ["GymTask", "gym_task"]

_EXTRA = 'pip install "lgssm-ppl[gym]"'
# Paper: zero-mean Gaussian exploration held for 3 steps, std the action's half-range.
_EXPLORATION_REPEAT = 3
_EXPLORATION_STD_FRACTION = 1.0
# Gymnasium's classic-control environments with a continuous action and a settable physics
# state ``env.unwrapped.state``: its coordinates, the probe's tolerance and the control kind.
_CLASSIC_STATES = {
    "PendulumEnv": ((Coordinate("theta", "rad", periodic=True),
                     Coordinate("thetadot", "rad/s", position=False)), (0.2,), "swingup"),
    "Continuous_MountainCarEnv": ((Coordinate("position", "m"),
                                   Coordinate("velocity", "m/s", position=False)), (0.1,), None),
}


def _gymnasium(name: str):
    # rgb_array frames need no display: SDL's dummy video driver keeps pygame (the
    # classic-control renderer) from looking for one and printing about it
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    try:
        import gymnasium
    except ImportError:
        raise UnknownPluginError(f"task {name!r} needs the optional package gymnasium, not "
                                 f"installed here: {_EXTRA}") from None
    return gymnasium


def _missing(gymnasium, name: str, env_id: str, err: Exception) -> UnknownPluginError:
    """A missing package, with the install that provides it: Gymnasium's extra for the
    environment's family, this package's ``gym`` extra for the classic-control ones."""
    first = (str(err).strip().splitlines() or [type(err).__name__])[0]
    entry = str(gymnasium.spec(env_id).entry_point)
    family = next((f for f in ("mujoco", "box2d", "toy_text") if f"envs.{f}" in entry), None)
    fix = (f'pip install "gymnasium[{family}]"' if family else
           f"{_EXTRA} (Gymnasium with its classic-control environments)")
    return UnknownPluginError(f"task {name!r} needs a package that is not installed "
                              f"({first}); {fix}")


def _make(gymnasium, env_id: str, name: str, **kwargs):
    try:
        return gymnasium.make(env_id, **kwargs)
    except (gymnasium.error.DependencyNotInstalled, ImportError) as err:
        raise _missing(gymnasium, name, env_id, err) from None


def _state_kind(unwrapped) -> str:
    """Where the ground truth comes from: ``"classic"``, ``"mujoco"`` or ``"observation"``."""
    if type(unwrapped).__name__ in _CLASSIC_STATES:
        return "classic"
    if all(hasattr(unwrapped, a) for a in ("model", "data", "set_state")):
        return "mujoco"
    return "observation"


class GymTask(Task):
    """A Gymnasium environment seen through its ``rgb_array`` render as a gray square image.

    A class per environment id is made by :func:`gym_task` (``TASKS.get("gym:Pendulum-v1")``);
    its ``name`` is the prefixed id.

    Args:
        image_size: image side in pixels.
        action_repeat: environment steps per task step (default 1).
        exploration_std: std of the exploration controls, in the action's units (default: the
            action's half-range, per dimension).
    """

    mirror_symmetric = False
    episode_length = 32
    # set by gym_task on the bound class
    _env_id: str
    _state_source: str
    _env_step: float

    def __init__(self, image_size: int = 64, action_repeat: int = 1,
                 exploration_std: float | None = None, **options):
        super().__init__(image_size, **options)
        if not (isinstance(action_repeat, (int, np.integer)) and not isinstance(action_repeat, bool)
                and action_repeat >= 1):
            raise ValueError(f"task {self.name!r}: action_repeat must be an integer >= 1 "
                             f"(environment steps per task step), got {action_repeat!r}")
        self.action_repeat = int(action_repeat)
        self.control_period = self.action_repeat * self._env_step
        self.substeps = self.action_repeat
        gymnasium = _gymnasium(self.name)
        size = self.image_shape[-1]
        sized = {"width": size, "height": size} if self._state_source == "mujoco" else {}
        self._env = _make(gymnasium, self._env_id, self.name, render_mode="rgb_array", **sized)
        self._unwrapped = self._env.unwrapped
        space = self._env.action_space
        self._dtype = space.dtype
        self._low = np.asarray(space.low, dtype=np.float64).reshape(-1).copy()
        self._high = np.asarray(space.high, dtype=np.float64).reshape(-1).copy()
        half_range = 0.5 * (self._high - self._low)
        self._exploration_std = (_EXPLORATION_STD_FRACTION * half_range if exploration_std is None
                                 else np.full(self.action_dim, float(exploration_std)))
        if not np.all(self._exploration_std > 0):
            raise ValueError(f"task {self.name!r}: exploration_std must be > 0, got "
                             f"{exploration_std!r}")
        self._periodic = np.array([c.periodic for c in self.coordinates], dtype=bool)
        self._reward = 0.0
        self.reset(seed=0)

    def reset(self, seed: int | None = None, state: np.ndarray | None = None) -> None:
        self._obs, _ = self._env.reset(seed=None if seed is None else int(seed))
        self._reward = 0.0
        if state is None:
            return
        state = np.asarray(state, dtype=np.float64)
        if state.shape != (len(self.state_names),) or not np.all(np.isfinite(state)):
            raise ValueError(f"task {self.name!r}: a state is {len(self.state_names)} finite "
                             f"numbers ({', '.join(self.state_names)}), got shape {state.shape}")
        if self._state_source == "classic":
            self._unwrapped.state = state.copy()
        elif self._state_source == "mujoco":
            nq = self._unwrapped.model.nq
            self._unwrapped.set_state(state[:nq], state[nq:])
        else:
            raise ValueError(f"task {self.name!r}: the environment's state cannot be set (its "
                             "ground truth is its observation); give the controller a goal "
                             "from a recorded frame instead of a state")

    def step(self, u: np.ndarray) -> None:
        action = check_action(self, u).astype(self._dtype).reshape(self._env.action_space.shape)
        reward = 0.0
        for _ in range(self.action_repeat):
            self._obs, r, _, _, _ = self._env.step(action)
            reward += float(r)
        self._reward = reward

    def step_reward(self) -> float:
        """The environment's reward summed over the ``action_repeat`` steps of the last
        :meth:`step`."""
        return self._reward

    def render(self) -> np.ndarray:
        rgb = np.ascontiguousarray(np.asarray(self._env.render())[..., :3], dtype=np.uint8)
        size = self.image_shape[-1]
        if rgb.shape[:2] != (size, size):
            from PIL import Image

            # area average (PIL's box filter) of the colour frame, then gray
            rgb = np.asarray(Image.fromarray(rgb).resize((size, size), Image.BOX))
        return np.rint(rgb @ LUMA).astype(np.uint8)

    def state(self) -> np.ndarray:
        if self._state_source == "classic":
            state = np.asarray(self._unwrapped.state, dtype=np.float64).reshape(-1)
        elif self._state_source == "mujoco":
            data = self._unwrapped.data
            state = np.concatenate([data.qpos, data.qvel]).astype(np.float64)
        else:
            state = np.asarray(self._obs, dtype=np.float64).reshape(-1)
        return wrap_periodic(state, self._periodic)

    def exploration_policy(self, rng: np.random.Generator):
        return gaussian_exploration(rng, self._exploration_std, self._low, self._high,
                                    repeat=_EXPLORATION_REPEAT)

    def goal_state(self) -> np.ndarray:
        """The pendulum: upright at rest; the mountain car: at the goal flag (position 0.45),
        at rest; a MuJoCo environment: its initial ``qpos`` at rest. An environment whose
        state cannot be set has none (a ``ValueError``)."""
        if self._state_source == "classic":
            goal = np.zeros(len(self.state_names))
            if hasattr(self._unwrapped, "goal_position"):
                goal[0] = float(self._unwrapped.goal_position)
            return goal
        if self._state_source == "mujoco":
            return np.concatenate([self._unwrapped.init_qpos,
                                   np.zeros(self._unwrapped.model.nv)]).astype(np.float64)
        raise ValueError(f"task {self.name!r} has no goal state: its ground truth is the "
                         "environment's observation, which cannot be set; give the controller "
                         "a goal from a recorded frame")

    def close(self) -> None:
        env = getattr(self, "_env", None)
        if env is not None:
            env.close()
            self._env = None


def _unknown(gymnasium, name: str, env_id: str, err: Exception) -> UnknownPluginError:
    ids = sorted(gymnasium.envs.registry)
    close = difflib.get_close_matches(env_id, ids, n=4, cutoff=0.5)
    hint = f"close: {', '.join('gym:' + c for c in close)}" if close else \
        "`python -c \"import gymnasium; gymnasium.pprint_registry()\"` lists them"
    first = (str(err).strip().splitlines() or [type(err).__name__])[0]
    return UnknownPluginError(f"unknown Gymnasium environment {name!r} ({first}); {hint}")


def gym_task(env_id: str, name: str) -> type[GymTask]:
    """The task class of the Gymnasium environment ``env_id`` (``"Pendulum-v1"``), named
    ``name``: the environment is made once to read its spaces, timestep and state.

    Raises:
        UnknownPluginError: no such environment, or a package it needs is not installed (the
            message names what to install).
        ValueError: it does not render ``rgb_array``, its action space is not a bounded
            ``Box``, or neither its physics state nor its observation is a vector.
    """
    gymnasium = _gymnasium(name)
    try:
        gymnasium.spec(env_id)
    except gymnasium.error.Error as err:
        raise _unknown(gymnasium, name, env_id, err) from None
    env = _make(gymnasium, env_id, name)
    try:
        modes = env.metadata.get("render_modes") or []
        if "rgb_array" not in modes:
            raise ValueError(f"task {name!r}: the environment renders {modes or 'nothing'}, not "
                             "rgb_array; a task needs camera frames (choose an environment "
                             "whose metadata lists 'rgb_array' among its render_modes)")
        space = env.action_space
        if not isinstance(space, gymnasium.spaces.Box):
            raise ValueError(f"task {name!r}: its action space is {space}, not a continuous Box; "
                             "a task needs continuous controls (e.g. gym:Pendulum-v1, "
                             "gym:MountainCarContinuous-v0)")
        if not (np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high))):
            raise ValueError(f"task {name!r}: its action space {space} is unbounded; the "
                             "exploration is scaled to the action's bounds, so a task needs "
                             "finite ones")
        unwrapped = env.unwrapped
        source = _state_kind(unwrapped)
        coordinates, probe, kind = _state_layout(name, env, unwrapped, source)
        step = _env_step(name, env, unwrapped)
        action_dim = int(np.prod(space.shape))
    finally:
        env.close()
    attrs = {
        "name": name,
        "__doc__": f"Gymnasium's ``{env_id}`` (``{name}``); see :class:`GymTask`.",
        "__module__": __name__,
        "_env_id": env_id,
        "_state_source": source,
        "_env_step": step,
        "coordinates": coordinates,
        "action_dim": action_dim,
        "control_period": step,
        "substeps": 1,
        "probe": probe,
        "control": ControlReport(kind=kind, angle=coordinates[0].name if kind else None,
                                 reward=f"Gymnasium's {env_id} reward, summed over its steps"),
    }
    cls = type("Gym_" + "".join(c if c.isalnum() else "_" for c in env_id), (GymTask,), attrs)
    cls.check_declarations()
    return cls


def _state_layout(name, env, unwrapped, source):
    """``(coordinates, probe, control kind)`` of the environment's ground truth."""
    if source == "classic":
        coordinates, tolerance, kind = _CLASSIC_STATES[type(unwrapped).__name__]
        return coordinates, ProbeSpec(reads=(coordinates[0].name,), tolerance=tolerance), kind
    if source == "mujoco":
        coordinates = state_coordinates(unwrapped.model, activations=False)
        read = [(c.name, probe_tolerance(c)) for c in coordinates if probe_tolerance(c)]
        probe = ProbeSpec(reads=tuple(n for n, _ in read),
                          tolerance=tuple(t for _, t in read)) if read else None
        return coordinates, probe, None
    shape = getattr(env.observation_space, "shape", None)
    if not shape or len(shape) != 1:
        raise ValueError(f"task {name!r}: the environment exposes no physics state and its "
                         f"observation space {env.observation_space} is not a vector, so "
                         "there is no ground truth to log as /state")
    return tuple(Coordinate(f"obs_{i}", "1") for i in range(shape[0])), None, None


def _env_step(name, env, unwrapped) -> float:
    """Seconds per environment step: its ``dt``, else one frame of its ``render_fps``."""
    dt = getattr(unwrapped, "dt", None)
    if isinstance(dt, (int, float)) and 0 < dt < math.inf:
        return float(dt)
    fps = env.metadata.get("render_fps")
    if isinstance(fps, (int, float)) and fps > 0:
        return 1.0 / float(fps)
    raise ValueError(f"task {name!r}: the environment says neither its timestep (dt) nor its "
                     "render_fps, so its control period is unknown")
