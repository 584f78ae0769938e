"""Any dm-control suite task as a task by name: ``dmc:DOMAIN-TASK`` (``dmc:cartpole-swingup``).

The physics is ``dm_control.suite.load(DOMAIN, TASK)``, stepped as the suite's own environment
steps it (``before_step``, the suite's physics sub-steps, ``after_step``) without its time limit,
so an episode is as long as asked. One control step holds the control for ``action_repeat`` of
the suite's control steps; the logged reward (:meth:`DMControlTask.step_reward`) is the suite's
reward summed over them. Frames come from the suite's camera ``camera`` (0 unless chosen) through
the tasks' shared :class:`~lgssm_ppl.tasks.base.GrayRenderer` (BT.601 gray, shadows,
reflections, skybox and multi-sampling off). The ground truth is the physics state
``physics.get_state()`` = ``(qpos, qvel, act)``, named after the model's joints
(:mod:`lgssm_ppl.tasks.joints`); the angles of unlimited hinges wrap to [-π, π).

A random start is the suite's own: its ``initialize_episode`` with its random state seeded by
the episode's seed. A given state (a control goal, ``lgssm control --goal``) is set with
``physics.set_state`` after that seeded start, so the task's other randomised parts (a target's
place) are the seed's.
"""
from __future__ import annotations

import difflib

import numpy as np

from lgssm_ppl.plugins import UnknownPluginError
from lgssm_ppl.tasks.base import (ControlReport, GrayRenderer, ProbeSpec, Task, check_action,
                                  gaussian_exploration)
from lgssm_ppl.tasks.gl import check_backend
from lgssm_ppl.tasks.joints import probe_tolerance, state_coordinates, wrap_periodic

check_backend()  # before importing mujoco, which refuses an unknown MUJOCO_GL with a traceback
import mujoco  # noqa: E402

__all__ = ["DMControlTask", "suite_task", "default_action_repeat"]

# Default control period: the suite's control steps nearest 0.06 s, the built-in pendulum's
# (3 physics steps of dm-control's 0.02 s pendulum): a 32-frame episode then spans ~2 s, long
# enough to show the motion a model must learn (cartpole: 6 steps of 0.01 s).
_TARGET_PERIOD = 0.06
# Paper: zero-mean Gaussian exploration held for 3 steps, std the actuator's half-range.
_EXPLORATION_REPEAT = 3
_EXPLORATION_STD_FRACTION = 1.0


def default_action_repeat(control_timestep: float) -> int:
    """The suite control steps per task step by default: those nearest 0.06 s, at least 1."""
    return max(1, int(round(_TARGET_PERIOD / control_timestep)))


class DMControlTask(Task):
    """A dm-control suite task seen through one of its cameras as a gray square image.

    A class per suite task is made by :func:`suite_task` (``TASKS.get("dmc:cartpole-swingup")``);
    its ``name`` is the prefixed id.

    Args:
        image_size: image side in pixels.
        action_repeat: the suite's control steps per task step (default: those nearest 0.06 s,
            :func:`default_action_repeat`); ``control_period`` is that many control timesteps.
        camera: the suite camera, an index or a name (default 0).
        exploration_std: std of the exploration controls, in the action's units (default: the
            action's half-range, per dimension).
    """

    mirror_symmetric = False
    episode_length = 32
    # set by suite_task on the bound class
    _domain: str
    _suite_task: str

    def __init__(self, image_size: int = 64, action_repeat: int | None = None,
                 camera: int | str = 0, exploration_std: float | None = None, **options):
        super().__init__(image_size, **options)
        from dm_control import suite

        self._env = suite.load(self._domain, self._suite_task, task_kwargs={"random": 0})
        self._physics = physics = self._env.physics
        model = physics.model.ptr
        step = float(self._env.control_timestep())
        self._n_sub = int(round(step / physics.timestep()))
        if action_repeat is None:
            action_repeat = default_action_repeat(step)
        if not (isinstance(action_repeat, (int, np.integer)) and not isinstance(action_repeat, bool)
                and action_repeat >= 1):
            raise ValueError(f"task {self.name!r}: action_repeat must be an integer >= 1 (the "
                             f"suite's {step:g} s control steps per task step), got "
                             f"{action_repeat!r}")
        self.action_repeat = int(action_repeat)
        self.control_period = self.action_repeat * step
        self.substeps = self.action_repeat  # suite control steps, each adding one reward
        spec = self._env.action_spec()
        self._low = np.broadcast_to(spec.minimum, spec.shape).astype(np.float64).copy()
        self._high = np.broadcast_to(spec.maximum, spec.shape).astype(np.float64).copy()
        half_range = 0.5 * (self._high - self._low)
        self._exploration_std = (_EXPLORATION_STD_FRACTION * half_range if exploration_std is None
                                 else np.full(self.action_dim, float(exploration_std)))
        if not np.all(self._exploration_std > 0):
            raise ValueError(f"task {self.name!r}: exploration_std must be > 0, got "
                             f"{exploration_std!r}")
        self._camera = self._camera_id(model, camera)
        self._periodic = np.array([c.periodic for c in self.coordinates], dtype=bool)
        size = self.image_shape[-1]
        model.vis.quality.offsamples = 0  # read when the framebuffer is made
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, size)
        model.vis.global_.offheight = max(model.vis.global_.offheight, size)
        self._renderer = GrayRenderer(model, size)
        self._reward = 0.0
        self.reset(seed=0)

    def _camera_id(self, model, camera) -> int:
        names = [model.camera(i).name for i in range(model.ncam)]
        if isinstance(camera, (int, np.integer)) and not isinstance(camera, bool) \
                and 0 <= camera < model.ncam:
            return int(camera)
        if isinstance(camera, str) and camera in names:
            return names.index(camera)
        raise ValueError(f"task {self.name!r}: camera {camera!r} is not one of the suite's "
                         f"cameras: an index 0..{model.ncam - 1} or a name "
                         f"({', '.join(names) or 'none'})")

    def reset(self, seed: int | None = None, state: np.ndarray | None = None) -> None:
        self._env.task.random.seed(seed)
        self._env.reset()
        if state is not None:
            state = np.asarray(state, dtype=np.float64)
            if state.shape != (len(self.state_names),) or not np.all(np.isfinite(state)):
                raise ValueError(f"task {self.name!r}: a state is {len(self.state_names)} finite "
                                 f"numbers ({', '.join(self.state_names)}), got shape "
                                 f"{state.shape}")
            with self._physics.reset_context():
                self._physics.set_state(state)
        self._reward = 0.0

    def step(self, u: np.ndarray) -> None:
        u = check_action(self, u)
        task, physics = self._env.task, self._physics
        reward = 0.0
        for _ in range(self.action_repeat):
            task.before_step(u, physics)
            physics.step(self._n_sub)
            task.after_step(physics)
            reward += float(task.get_reward(physics))
        self._reward = reward

    def step_reward(self) -> float:
        """The suite's reward summed over the ``action_repeat`` control steps of the last
        :meth:`step` (the suite's return is its sum over 1000 of its control steps)."""
        return self._reward

    def render(self) -> np.ndarray:
        return self._renderer.render(self._physics.data.ptr, self._camera)

    def state(self) -> np.ndarray:
        return wrap_periodic(self._physics.get_state(), self._periodic)

    def exploration_policy(self, rng: np.random.Generator):
        return gaussian_exploration(rng, self._exploration_std, self._low, self._high,
                                    repeat=_EXPLORATION_REPEAT)

    def goal_state(self) -> np.ndarray:
        """The model's reference configuration ``qpos0`` at rest: upright for the suite's
        pendulum, cartpole and acrobot (their swing-up goal)."""
        model = self._physics.model.ptr
        return np.concatenate([model.qpos0, np.zeros(model.nv + model.na)]).astype(np.float64)

    def trial_starts(self, n: int, seed: int = 0) -> np.ndarray:
        """``n`` of the suite's own random starts ``(n, Ds)`` for a paired experiment
        (``lgssm control --experiment``): start ``i`` is the suite's start for the seed drawn
        from ``(seed, i)``, so the same trials come back for the same seed, whatever ``n``."""
        if not (isinstance(n, (int, np.integer)) and n >= 1):
            raise ValueError(f"n: expected a number of trials >= 1, got {n!r}")
        starts = []
        for i in range(int(n)):
            self.reset(seed=int(np.random.SeedSequence([int(seed), i]).generate_state(1)[0]))
            starts.append(self.state())
        return np.stack(starts)

    def warnings(self) -> dict[str, int]:
        """MuJoCo warnings raised since the last reset, by name (empty when none)."""
        return {mujoco.mjtWarning(i).name: int(w.number)
                for i, w in enumerate(self._physics.data.ptr.warning) if w.number}


def _suite_ids() -> list[str]:
    from dm_control import suite

    return sorted(f"{domain}-{task}" for domain, task in suite.ALL_TASKS)


def suite_task(ident: str, name: str) -> type[DMControlTask]:
    """The task class of the suite task ``ident`` (``"cartpole-swingup"``), named ``name``.

    Raises:
        UnknownPluginError: no such suite task (the message lists close ones).
    """
    from dm_control import suite

    domain, _, task = ident.partition("-")
    if (domain, task) not in set(suite.ALL_TASKS):
        ids = _suite_ids()
        close = difflib.get_close_matches(ident, ids, n=4, cutoff=0.5)
        hint = (f"close: {', '.join('dmc:' + c for c in close)}" if close else
                f"suite domains: {', '.join(sorted({d for d, _ in suite.ALL_TASKS}))}")
        raise UnknownPluginError(f"unknown dm-control suite task {name!r} (expected "
                                 f"dmc:DOMAIN-TASK); {hint}")
    env = suite.load(domain, task, task_kwargs={"random": 0})
    try:
        coordinates = state_coordinates(env.physics.model.ptr)
        action_dim = int(np.prod(env.action_spec().shape))
        step = float(env.control_timestep())
    finally:
        env.close()
    repeat = default_action_repeat(step)
    attrs = {
        "name": name,
        "__doc__": f"dm-control's ``{domain} {task}`` (``{name}``); see :class:`DMControlTask`.",
        "__module__": __name__,
        "_domain": domain,
        "_suite_task": task,
        "coordinates": coordinates,
        "action_dim": action_dim,
        "control_period": repeat * step,
        "substeps": repeat,
        "probe": _probe(coordinates),
        "control": _control_report(domain, task, coordinates),
    }
    cls = type(f"DMC_{domain}_{task}", (DMControlTask,), attrs)
    cls.check_declarations()
    return cls


def _probe(coordinates) -> ProbeSpec | None:
    """The probe reads every position a frame shows as such (angles and lengths, not
    quaternion entries), each with :func:`~lgssm_ppl.tasks.joints.probe_tolerance`."""
    read = [(c.name, probe_tolerance(c)) for c in coordinates if probe_tolerance(c) is not None]
    if not read:
        return None
    return ProbeSpec(reads=tuple(n for n, _ in read), tolerance=tuple(t for _, t in read))


def _control_report(domain: str, task: str, coordinates) -> ControlReport:
    """A suite ``swingup*`` or ``balance*`` task of one unlimited hinge (pendulum, cartpole)
    is scored as the pendulum's (upright measures on that angle, from the goal ``qpos0``);
    any other by its tracking cost and the suite's return."""
    reward = f"dm-control's {domain} {task} reward, summed over the suite's control steps"
    angles = [c.name for c in coordinates if c.periodic]
    kind = next((k for k in ("swingup", "balance") if task.startswith(k)), None)
    if kind is None or len(angles) != 1:
        return ControlReport(reward=reward)
    return ControlReport(kind=kind, angle=angles[0], reward=reward)
