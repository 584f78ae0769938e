"""The dm-control pendulum seen by a side camera as a 64x64 grayscale image (section IV-A).

The physics is ``dm_control.suite.load("pendulum", "swingup")``: a 0.5 m pole with a 1 kg bob on
a damped hinge, torque limited to the actuator's ctrlrange [-1, 1] N m, 0.02 s physics step. The
hinge angle is 0 with the pole upright; gravity alone needs ~4.9 N m to hold it level, so the
torque can only pump energy in and the pendulum swings rather than being driven anywhere.

Frames come from the tasks' shared :class:`~lgssm_ppl.tasks.base.GrayRenderer`, with
multi-sampling off too. The physics is read by name (the ``hinge`` joint), as dm-control's own
suite does.
"""
from __future__ import annotations

import numpy as np

from lgssm_ppl.plugins import TASKS
from lgssm_ppl.tasks.base import (ControlReport, Coordinate, GrayRenderer, ProbeSpec, Task,
                                  check_action, gaussian_exploration)
from lgssm_ppl.tasks.gl import check_backend

check_backend()  # before importing mujoco, which refuses an unknown MUJOCO_GL with a traceback
import mujoco  # noqa: E402

__all__ = ["PendulumTask", "PendulumBalanceTask", "PendulumSwingupTask"]

# 3 physics steps of 0.02 s: 32 frames span 1.9 s, a bit more than one small-swing period
# (2π·sqrt(l/g) = 1.4 s), so an episode shows the whole oscillation.
_SUBSTEPS = 3
# Paper: zero-mean Gaussian exploration with an action repeat of 3 (section IV).
_ACTION_REPEAT = 3
# Exploration std as a fraction of the torque half-range. The torque is weak next to gravity, so
# the control's visible effect is small; a std of the full half-range makes it as large as it can
# be while most draws (68 %) stay inside the bounds rather than piling up at the clip.
_EXPLORATION_STD_FRACTION = 1.0
# Random start: any angle (as dm-control's swingup), plus an initial speed so that episodes also
# cover fast swings; 3 rad/s at the bottom lifts the bob ~0.2 m.
_MAX_INITIAL_SPEED = 3.0
# Free camera on the hinge's side, looking along the hinge axis; at 1.4 m with MuJoCo's 45° fovy
# the view spans 1.16 m, framing the full 1.1 m swing (pole 0.5 m + bob radius 0.05 m each way).
# The floor is hidden (moved to a geom group the camera does not draw): edge-on it would only
# add a band of grid texture that carries no state.
_CAMERA = dict(lookat=(0.0, 0.0, 0.6), distance=1.4, azimuth=90.0, elevation=0.0)
_HIDDEN_GROUP = 5  # MuJoCo draws geom groups 0-5; 5 is unused by the model
_HINGE = "hinge"  # dm-control's name for the pole's joint


def _wrap(angle: float) -> float:
    """``angle`` wrapped to [-π, π)."""
    return float((angle + np.pi) % (2.0 * np.pi) - np.pi)


@TASKS.register("pendulum")
class PendulumTask(Task):
    """Image-observed pendulum; ground truth ``(angle, angular_velocity)``, angle wrapped to [-π, π).

    Args:
        image_size: image side in pixels (64 in the paper).
        exploration_std: std of the exploration torque in N m (default: the torque half-range).
        upright_share: share of random starts drawn near upright inside the recoverable set
            (:meth:`balance_start`) instead of uniformly; e.g. ``lgssm collect pendulum
            --option upright_share=0.5`` for data that covers balancing.
        swing_share: share of random starts drawn with about the energy of the pole at rest
            upright (:meth:`swing_start`): a pole that passes upright at up to ~3 rad/s or turns
            back within ~1.2 rad of it, the swing-up's approach, which uniform starts with
            speeds up to 3 rad/s rarely show (their energy is far below upright's). With
            ``upright_share`` the two shares are drawn from one number and must sum to <= 1.
        torque_limit: the actuator's bound in N m (default: dm-control's 1). ``torque_limit=2``
            reproduces the released code's setting: Gym's pendulum (±2 N m, g = 10, m = l = 1)
            holds ~0.4 rad at rest, twice dm-control's ~0.2, and so does this pendulum at ±2 N m
            (the recoverable set of :meth:`balance_linearisation` doubles). Only the control's
            range changes (gear, mass, damping stay dm-control's), and the exploration std
            follows it. It is **not** the benchmark's physics: results with it are reported
            apart, and a model is trained on data collected with the same limit (the option is
            recorded in every episode's metadata).
    """

    name = "pendulum"
    # tasks whose frames and physics are the same: a model trained on one serves the other
    observation_task = "pendulum"
    action_dim = 1
    coordinates = (Coordinate("angle", "rad", periodic=True),
                   Coordinate("angular_velocity", "rad/s", position=False))
    control_period = _SUBSTEPS * 0.02
    substeps = _SUBSTEPS  # physics steps per control step
    episode_length = 32
    # a frame shows the angle (the speed needs two); within 0.2 rad of the truth counts
    probe = ProbeSpec(reads=("angle",), tolerance=(0.2,), label="angle")
    # what closed-loop control to upright is here: from any start a swing-up (the balance
    # task's starts are the ones a controller can hold without swinging round)
    control = ControlReport(kind="swingup", angle="angle",
                            reward="dm-control's reward: physics steps within 8 deg of upright")
    # `lgssm control --task pendulum` runs dm-control's benchmark (at rest, uniform angle; its
    # return); its experiment runs balance, from starts a controller can recover
    control_task = "pendulum_swingup"
    experiment_task = "pendulum_balance"
    # dm-control's actuator bound in N m (the ``torque_limit`` option changes it)
    torque_limit = 1.0
    # The hinge sits on the image's middle column and gravity, damping and the symmetric
    # torque range do not tell left from right: the mirrored episode (frames flipped, torques
    # negated) is the episode of the mirrored start (tests/test_pendulum.py renders and
    # simulates it). Training on mirrored windows (train.mirror) evens out a model's sides
    # (figures: the docs' control settings page).
    mirror_symmetric = True

    def __init__(self, image_size: int = 64, exploration_std: float | None = None,
                 upright_share: float = 0.0, torque_limit: float | None = None,
                 swing_share: float = 0.0, **options):
        if torque_limit is not None and not (
                isinstance(torque_limit, (int, float, np.integer, np.floating))
                and not isinstance(torque_limit, bool) and 0.0 < float(torque_limit) <= 10.0):
            raise ValueError(f"torque_limit must be a number of N m in (0, 10] (dm-control's "
                             f"pendulum has 1; the released code's Gym setting is 2), got "
                             f"{torque_limit!r}")
        if not 0.0 <= upright_share <= 1.0:
            raise ValueError(f"upright_share must be in [0, 1] (the share of random starts drawn "
                             f"near upright, inside the recoverable set), got {upright_share}")
        if not (0.0 <= swing_share <= 1.0 and upright_share + swing_share <= 1.0):
            raise ValueError(f"swing_share must be in [0, 1] and upright_share + swing_share at "
                             f"most 1 (shares of the random starts), got swing_share="
                             f"{swing_share} with upright_share={upright_share}")
        self._upright_share = float(upright_share)
        self._swing_share = float(swing_share)
        super().__init__(image_size, **options)
        self._torque_option, self._exploration_option = torque_limit, exploration_std
        self._additions, self._renderer = (), None
        self._build_scene(())
        self.reset(seed=0)

    def _build_scene(self, additions: tuple) -> None:
        """Load dm-control's pendulum, compiled with the scene ``additions`` (:meth:`scene`),
        and build the renderer, camera and render options on it."""
        from dm_control import suite

        if additions:
            # dm-control's own pendulum model, compiled with the additions
            from dm_control.mujoco import wrapper
            from dm_control.rl import control
            from dm_control.suite import pendulum as dm_pendulum

            from lgssm_ppl.tasks.scene.view import compile_scene

            xml, assets = dm_pendulum.get_model_and_assets()
            model = compile_scene(mujoco.MjSpec.from_string(xml, include=assets), additions)
            physics = dm_pendulum.Physics.from_model(wrapper.MjModel(model))
            self._env = control.Environment(physics, dm_pendulum.SwingUp(random=None))
        else:
            self._env = suite.load("pendulum", "swingup")
        self._physics = self._env.physics
        model, data = self._physics.model.ptr, self._physics.data.ptr
        if abs(model.opt.timestep * _SUBSTEPS - self.control_period) > 1e-12:
            raise ValueError(f"dm-control pendulum timestep changed to {model.opt.timestep} s")
        self._model, self._data = model, data
        joint = model.joint(_HINGE).id
        self._q, self._qd = int(model.jnt_qposadr[joint]), int(model.jnt_dofadr[joint])
        torque_limit, exploration_std = self._torque_option, self._exploration_option
        if torque_limit is not None:
            # the motor's gear is 1: its ctrlrange is the torque's range in N m
            model.actuator_ctrlrange[:] = [-float(torque_limit), float(torque_limit)]
        self.torque_limit = float(model.actuator_ctrlrange[0, 1] * model.actuator_gear[0, 0])
        self._low = model.actuator_ctrlrange[:, 0].astype(np.float64).copy()
        self._high = model.actuator_ctrlrange[:, 1].astype(np.float64).copy()
        half_range = 0.5 * (self._high - self._low)
        self._exploration_std = (
            _EXPLORATION_STD_FRACTION * half_range
            if exploration_std is None
            else np.full(1, float(exploration_std))
        )
        if not np.all(self._exploration_std > 0):
            raise ValueError(f"exploration_std must be > 0, got {exploration_std!r}")
        # Multi-sampling is read when the renderer's framebuffer is made: set it first.
        model.vis.quality.offsamples = 0
        if self._renderer is not None:
            self._renderer.close()
        self._renderer = GrayRenderer(model, self.image_shape[-1])
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        self._camera.lookat[:] = _CAMERA["lookat"]
        self._camera.distance = _CAMERA["distance"]
        self._camera.azimuth = _CAMERA["azimuth"]
        self._camera.elevation = _CAMERA["elevation"]
        self._option = mujoco.MjvOption()
        model.geom_group[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "floor")] = _HIDDEN_GROUP
        self._option.geomgroup[_HIDDEN_GROUP] = 0
        self._additions = tuple(additions)

    def scene(self, additions: tuple = ()):
        """The pendulum's scene (:meth:`Task.scene`): the pole's geoms are the system, the
        hinge the centre of its 0.55 m reach; no floor in view. New ``additions`` rebuild the
        model (call it before :meth:`reset`)."""
        from lgssm_ppl.tasks.scene.view import SceneView

        if tuple(additions) != self._additions:
            self._build_scene(tuple(additions))
            self.reset(seed=0)
        model = self._model
        pole = model.body("pole").id
        return SceneView(task=self.name, model=model, data=self._data, camera=self._camera,
                         option=self._option, system_geoms=tuple(
                             int(g) for g in np.flatnonzero(model.geom_bodyid == pole)),
                         floor_geom=None, center=tuple(_CAMERA["lookat"]), radius=0.55,
                         substeps=self.substeps)

    def reset(self, seed: int | None = None, state: np.ndarray | None = None) -> None:
        if state is None:
            rng = np.random.default_rng(seed)
            # a share of the starts near upright and slow, which random starts rarely visit (a
            # balancing model needs them); no draw at all with the default 0, so seeds keep
            # their starts
            share = self._upright_share + self._swing_share
            draw = rng.uniform() if share > 0 else 1.0
            if draw < self._upright_share:
                state = self.balance_start(rng)
            elif draw < share:
                state = self.swing_start(rng)
            else:
                state = np.array([rng.uniform(-np.pi, np.pi),
                                  rng.uniform(-_MAX_INITIAL_SPEED, _MAX_INITIAL_SPEED)])
        state = np.asarray(state, dtype=np.float64)
        if state.shape != (2,) or not np.all(np.isfinite(state)):
            raise ValueError(
                f"pendulum state must be finite (angle, angular_velocity) of shape (2,), "
                f"got {state.shape} {state.tolist()}"
            )
        mujoco.mj_resetData(self._model, self._data)
        self._data.qpos[self._q] = state[0]
        self._data.qvel[self._qd] = state[1]
        self._data.ctrl[:] = 0.0
        mujoco.mj_forward(self._model, self._data)
        self._reward = 0.0

    def step(self, u: np.ndarray) -> None:
        self._data.ctrl[:] = check_action(self, u)
        reward = 0.0
        for _ in range(_SUBSTEPS):
            mujoco.mj_step(self._model, self._data)
            # dm-control's swingup reward after each physics step (it reads the pole's
            # orientation, which mj_step leaves at the step's start: bring it up to date)
            mujoco.mj_kinematics(self._model, self._data)
            reward += float(self._env.task.get_reward(self._physics))
        self._reward = reward

    def step_reward(self) -> float:
        """dm-control's ``pendulum swingup`` reward (1 per physics step with the pole within 8
        degrees of upright) summed over the last :meth:`step`'s physics steps; its episode
        return is the sum over 1000 physics steps (333 steps of 3 here, plus one)."""
        return self._reward

    def render(self) -> np.ndarray:
        return self._renderer.render(self._data, self._camera, self._option)

    def state(self) -> np.ndarray:
        return np.array([_wrap(self._data.qpos[self._q]), float(self._data.qvel[self._qd])])

    def exploration_policy(self, rng: np.random.Generator):
        return gaussian_exploration(rng, self._exploration_std, self._low, self._high,
                                    repeat=_ACTION_REPEAT)

    def goal_state(self) -> np.ndarray:
        """Upright and at rest (the swing-up goal)."""
        return np.zeros(2)

    # ------------------------------------------------------------------ balance

    def balance_linearisation(self) -> dict:
        """The hinge's dynamics linearised at upright, measured on the simulator itself:
        ``theta_dd = omega2 * theta - damping * theta_d + gain * u`` (``omega2`` from gravity,
        ``gain`` from the actuator, ``damping`` from the joint), and its unstable mode
        ``s = theta + (lam / omega2) * theta_d``, which obeys ``s_d = lam * s + (lam / omega2)
        * gain * u`` with ``lam > 0`` the unstable eigenvalue.

        A bounded torque ``|u| <= u_max`` holds the mode only while ``|s| < gain * u_max /
        omega2`` (``s_max``): beyond it no controller can balance without swinging round.
        dm-control's pendulum gives ``omega2 ~ 19.6``, ``gain ~ 4``, ``s_max ~ 0.2 rad``.
        """
        if getattr(self, "_balance", None) is None:
            eps = 1e-4

            def qacc(q, qd, u):
                mujoco.mj_resetData(self._model, self._data)
                self._data.qpos[self._q], self._data.qvel[self._qd] = q, qd
                self._data.ctrl[:] = u
                mujoco.mj_forward(self._model, self._data)
                return float(self._data.qacc[self._qd])

            saved = self.state()
            try:
                base = qacc(0.0, 0.0, 0.0)
                omega2 = (qacc(eps, 0.0, 0.0) - base) / eps
                damping = -(qacc(0.0, eps, 0.0) - base) / eps
                gain = qacc(0.0, 0.0, 1.0) - base
            finally:
                self.reset(state=saved)
            lam = float(0.5 * (-damping + np.sqrt(damping ** 2 + 4.0 * omega2)))
            u_max = float(min(-self._low[0], self._high[0]))
            self._balance = {"omega2": omega2, "damping": damping, "gain": gain, "lam": lam,
                             "u_max": u_max, "s_max": gain * u_max / omega2}
        return dict(self._balance)

    def unstable_mode(self, state) -> float:
        """``s = wrap(theta) + (lam / omega2) * theta_d`` of :meth:`balance_linearisation`."""
        lin = self.balance_linearisation()
        state = np.asarray(state, dtype=np.float64)
        return float(_wrap(state[0]) + lin["lam"] / lin["omega2"] * state[1])

    def recoverable(self, state, margin: float = 1.0) -> bool:
        """Whether a controller with the full torque can still balance ``(angle, velocity)``
        without swinging round: ``|s| < margin * s_max`` (linearised at upright, so only near
        it: a start more than ~0.3 rad off upright is not judged by this)."""
        return abs(self.unstable_mode(state)) < margin * self.balance_linearisation()["s_max"]

    def balance_start(self, rng: np.random.Generator, fraction: float = 0.8,
                      max_angle: float = 0.2) -> np.ndarray:
        """A start near upright that a balancing controller can recover: angle uniform in
        ``±max_angle``, unstable mode ``s`` uniform in ``±fraction * s_max``, the velocity that
        gives that ``s``."""
        if not 0.0 < fraction < 1.0:
            raise ValueError(f"fraction must be in (0, 1): the share of s_max a start may use, got {fraction}")
        lin = self.balance_linearisation()
        angle = rng.uniform(-max_angle, max_angle)
        s = rng.uniform(-fraction, fraction) * lin["s_max"]
        return np.array([angle, (s - angle) * lin["omega2"] / lin["lam"]])

    def swing_start(self, rng: np.random.Generator, low: float = -0.5, high: float = 0.3,
                    max_angle: float = 1.3) -> np.ndarray:
        """A start that approaches upright with about the energy of the pole at rest there,
        as a swing-up arrives: ``e = theta_d**2 / 2 + omega2 * (cos(theta) - 1)`` (0 at rest
        upright, ``-2 omega2`` at rest hanging) uniform in ``[low, high] * omega2``, the angle
        uniform over where that energy can be within ``max_angle`` of upright, the velocity
        towards upright. The defaults span a pole turning back 1.05 rad off upright to one
        passing it at ~3.4 rad/s (``omega2 ~ 19.6``); the hinge's damping then takes the
        energy down over the episode (uniform starts with speeds up to 3 rad/s rarely come
        near upright at speed)."""
        omega2 = self.balance_linearisation()["omega2"]
        if not (-2.0 < low < high and 0.0 < max_angle <= np.pi
                and low > np.cos(max_angle) - 1.0):
            raise ValueError(f"swing_start needs -2 < low < high (energies in units of omega2) "
                             f"and low > cos(max_angle) - 1 (some angle within max_angle must "
                             f"have that energy), got low={low}, high={high}, "
                             f"max_angle={max_angle}")
        e = rng.uniform(low, high) * omega2
        while True:
            angle = rng.uniform(-max_angle, max_angle)
            kinetic = e - omega2 * (np.cos(angle) - 1.0)
            if kinetic >= 0.0:
                break
        return np.array([angle, -np.sign(angle) * np.sqrt(2.0 * kinetic)])

    def warnings(self) -> dict[str, int]:
        """MuJoCo warnings raised since the last reset, by name (empty when none)."""
        return {mujoco.mjtWarning(i).name: int(w.number)
                for i, w in enumerate(self._data.warning) if w.number}


@TASKS.register("pendulum_balance")
class PendulumBalanceTask(PendulumTask):
    """Balance upright: dm-control's pendulum unchanged, each episode starting near upright
    inside the recoverable set (:meth:`PendulumTask.balance_start`), so every start can be
    balanced; frames, physics and controls are the ``pendulum`` task's, so a pendulum model
    serves both.

    Args:
        image_size, exploration_std: as :class:`PendulumTask`.
        start_fraction: the share of ``s_max`` a start's unstable mode may use (0.8).
        max_angle: the largest start angle off upright, in rad (0.2).
        lead_in: frames the pendulum swings free (zero torque) before the drawn state is
            reached (3). A controller sees motion only across frames, as PC3's and PCC's stacked
            frames show it; without a lead-in it must act at frame 0 without knowing the speed,
            and one wrong push takes a start at 0.8 ``s_max`` outside the recoverable set. The
            episode starts at the state that reaches the drawn one after ``lead_in`` free frames
            (solved on the simulator); ``lgssm control`` then plans first at frame ``lead_in``,
            and judges the start there.
    """

    name = "pendulum_balance"
    episode_length = 100
    control = ControlReport(kind="balance", angle="angle",
                            reward="dm-control's reward: physics steps within 8 deg of upright")
    control_task = None
    experiment_task = None

    def __init__(self, image_size: int = 64, exploration_std: float | None = None,
                 start_fraction: float = 0.8, max_angle: float = 0.2, lead_in: int = 3,
                 **options):
        if not 0.0 < start_fraction < 1.0:
            raise ValueError(f"start_fraction must be in (0, 1), got {start_fraction}")
        if not 0.0 < max_angle <= 0.3:
            raise ValueError(f"max_angle must be in (0, 0.3] rad (the linearisation holds near "
                             f"upright), got {max_angle}")
        if not (isinstance(lead_in, (int, np.integer)) and not isinstance(lead_in, bool)
                and 0 <= lead_in <= 10):
            raise ValueError(f"lead_in must be an integer in [0, 10] (free frames before the drawn "
                             f"start), got {lead_in!r}")
        self._start_fraction, self._max_angle = float(start_fraction), float(max_angle)
        self.lead_in_frames = int(lead_in)
        super().__init__(image_size, exploration_std, **options)

    def reset(self, seed: int | None = None, state: np.ndarray | None = None) -> None:
        """A random start (``state=None``): the state that reaches a drawn recoverable state
        after ``lead_in`` free frames; an explicit ``state`` is used as it is."""
        if state is None and getattr(self, "_start_fraction", None) is not None:
            target = self.balance_start(np.random.default_rng(seed), self._start_fraction,
                                        self._max_angle)
            state = self.lead_in_state(target)
        super().reset(seed=seed, state=state)

    def trial_starts(self, n: int, seed: int = 0) -> np.ndarray:
        """``n`` episode starts ``(n, 2)`` for a paired experiment (``lgssm control --experiment``):
        start ``i`` is the state whose ``lead_in`` free frames reach the recoverable state drawn
        from seed ``(seed, i)``, so the same trials come back for the same seed, whatever ``n``."""
        if not (isinstance(n, (int, np.integer)) and n >= 1):
            raise ValueError(f"n: expected a number of trials >= 1, got {n!r}")
        return np.stack([
            self.lead_in_state(self.balance_start(np.random.default_rng([int(seed), i]),
                                                  self._start_fraction, self._max_angle))
            for i in range(int(n))])

    def free_frames(self, state, frames: int) -> np.ndarray:
        """The state after ``frames`` frames at zero torque from ``state`` (the simulator's)."""
        PendulumTask.reset(self, state=np.asarray(state, dtype=np.float64))
        for _ in range(frames):
            self.step(np.zeros(1))
        return self.state()

    def lead_in_state(self, target, frames: int | None = None) -> np.ndarray:
        """The state from which ``frames`` (default ``lead_in``) free frames reach ``target``:
        Newton's method on the simulator's own frame map (converges to ~1e-10 in a few
        iterations near upright, where the map is nearly linear)."""
        frames = self.lead_in_frames if frames is None else int(frames)
        target = np.asarray(target, dtype=np.float64)
        x = target.copy()
        if frames == 0:
            return x
        eps = 1e-6
        for _ in range(20):
            r = self.free_frames(x, frames) - target
            if np.max(np.abs(r)) < 1e-10:
                break
            J = np.column_stack([(self.free_frames(x + eps * e, frames) - target - r) / eps
                                 for e in np.eye(2)])
            x = x - np.linalg.solve(J, r)
        else:
            raise RuntimeError(f"lead-in state for {target.tolist()} did not converge")
        return x


@TASKS.register("pendulum_swingup")
class PendulumSwingupTask(PendulumTask):
    """dm-control's ``pendulum swingup`` as its benchmark runs it: the pole starts at rest at an
    angle uniform in [-π, π) (dm-control's ``SwingUp.initialize_episode``), and the return is
    dm-control's reward, 1 per 0.02 s physics step with the pole within 8 degrees of upright,
    summed over the 20 s episode (:meth:`PendulumTask.step_reward`; 333 control steps of 3
    physics steps, the anchors' action repeat of 2-4). Frames, physics and controls are the
    ``pendulum`` task's, so a pendulum model serves it.
    """

    name = "pendulum_swingup"
    # 333 control steps of 0.06 s: dm-control's 20 s episode (999 of its 1000 physics steps)
    episode_length = 334
    control_task = None
    experiment_task = None
    def reset(self, seed: int | None = None, state: np.ndarray | None = None) -> None:
        """A random start (``state=None``): at rest, angle uniform in [-π, π) as dm-control's."""
        if state is None:
            state = np.array([np.random.default_rng(seed).uniform(-np.pi, np.pi), 0.0])
        super().reset(seed=seed, state=state)
