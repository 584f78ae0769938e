"""UR10 visual reacher: the 2-D reaching task of section IV-B (SenseAct's UR-Reacher-2).

Generative program of one step: frame ``x_k`` is rendered by a fixed side camera; the commanded
velocities ``u_k = (q̇2*, q̇3*)`` of the shoulder-lift and elbow joints, clipped to ±0.5 rad/s, are
held for ``control_period = 0.5`` s by velocity servos while the other four joints are held at
``HOME`` by position servos; this gives ``x_{k+1}``. The arm's own weight is compensated (as the
robot's controller does), so the servos only fight inertia and the joints track their commands.
Joints 2 and 3 stay inside ``WORKSPACE_LOW..WORKSPACE_HIGH``, a box where the whole arm is in
frame and clear of the floor. The ground truth ``(q2, q3, q̇2, q̇3)`` is for evaluation only.

The model (``ur10/ur10.xml``, ``ur10/scene.xml``) is built from the published UR10 DH table;
``ur10/README.md`` says where each number came from.
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np

from lgssm_ppl.plugins import TASKS
from lgssm_ppl.tasks.base import (ControlReport, Coordinate, GrayRenderer, ProbeSpec, Task,
                                  check_action, gaussian_exploration)
from lgssm_ppl.tasks.gl import check_backend

check_backend()  # before importing mujoco, which refuses an unknown MUJOCO_GL with a traceback
import mujoco  # noqa: E402

__all__ = ["UR10ReacherTask", "SCENE_XML", "HOME", "WORKSPACE_LOW", "WORKSPACE_HIGH"]

SCENE_XML = Path(__file__).with_name("ur10") / "scene.xml"
CAMERA = "side"

JOINTS = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
)
# Joints 2 and 3 are commanded; the others are held.
MOVED = np.array([1, 2])
HELD = np.array([0, 3, 4, 5])

# Home pose (rad), joints 1..6. Joint 1 at 0 puts the arm's plane of motion at world y = 0,
# facing the camera; wrist 1 at -90° continues wrist 2 along the forearm and wrist 2 at 90°
# points the flange at right angles to it, so the tool reads as a hook in the image.
# Joints 2 and 3 at HOME are the centre of the workspace and the default goal.
HOME = np.deg2rad([0.0, -90.0, -70.0, -90.0, 90.0, 0.0])

# Safe box for (q2, q3), rad: upper arm 60°..120° above horizontal, forearm between pointing up
# and 20° below horizontal. Over the whole box every moving geom stays > 4 cm above the floor
# and inside the camera frame (tests/test_ur10.py checks both).
WORKSPACE_LOW = np.deg2rad([-120.0, -110.0])
WORKSPACE_HIGH = np.deg2rad([-60.0, -30.0])
# Random starts are drawn this far inside the box. At the default exploration a quarter of the
# frames lie within 0.02 rad of a wall (the data show the arm stopped by it, too).
START_MARGIN = np.deg2rad(10.0)

SPEED_LIMIT = 0.5  # rad/s on joints 2 and 3 (section IV-B)
# rad/s per joint. The released collection script uses 0.1, but the controller commands up to
# the 0.5 rad/s limit: a one-hour model trained on 0.1 drove the arm away from every goal
# (costs 3x those of holding the start), one trained on 0.2 reaches all six goals
# (docs/design/control-settings.md). About 11 % of the draws then exceed 0.3 rad/s.
EXPLORATION_STD = 0.2
ACTION_REPEAT = 3  # each exploration draw is held for 3 steps
# Middle of the side camera's view in the arm's plane (y = 0), m: where scene perturbations
# place what they put between the camera and the arm, or behind it.
_SCENE_CENTER = (0.36, 0.0, 0.72)



@TASKS.register("ur10")
class UR10ReacherTask(Task):
    """Velocity control of UR10 joints 2 and 3 from 64x64 grayscale side views.

    Args:
        image_size: image side in pixels (64 in the paper).
        exploration_std: std of the exploration speeds in rad/s (default 0.2, twice the
            released collection script's 0.1, so the data show the speeds MPC commands).

    Attributes:
        model, data: the ``mujoco.MjModel`` / ``mujoco.MjData`` being simulated (read them; the
            task owns writes).
    """

    name = "ur10"
    action_dim = 2
    coordinates = (Coordinate("shoulder_lift_angle", "rad"), Coordinate("elbow_angle", "rad"),
                   Coordinate("shoulder_lift_velocity", "rad/s", position=False),
                   Coordinate("elbow_velocity", "rad/s", position=False))
    control_period = 0.5
    substeps = 100  # physics steps of 5 ms per control step (checked against the model)
    episode_length = 15
    # a frame shows both joint angles; a mean error of 0.05 rad over them counts as within
    probe = ProbeSpec(reads=("shoulder_lift_angle", "elbow_angle"), tolerance=(0.05, 0.05),
                      label="joint")
    control = ControlReport(kind="reach")
    # the 9-step MPC horizon: 4 filtered + 9 predicted frames fit a 15-frame episode
    evaluation_horizon = 9

    def __init__(self, image_size: int = 64, exploration_std: float | None = None,
                 exploration_rest: float = 0.0, **options):
        super().__init__(image_size, **options)
        std = EXPLORATION_STD if exploration_std is None else exploration_std
        if not (isinstance(std, (int, float, np.floating)) and 0 < float(std) <= SPEED_LIMIT):
            raise ValueError(f"exploration_std: got {exploration_std!r}, expected a speed in "
                             f"(0, {SPEED_LIMIT}] rad/s (default {EXPLORATION_STD})")
        self._exploration_std = np.full(2, float(std))
        if not (isinstance(exploration_rest, (int, float, np.floating))
                and 0.0 <= float(exploration_rest) < 1.0):
            raise ValueError(f"exploration_rest: got {exploration_rest!r}, expected the "
                             "probability in [0, 1) that an exploration block is zero (default 0)")
        self._exploration_rest = float(exploration_rest)
        self._additions, self._renderer = (), None
        self._build_scene(())
        self._low = np.full(2, -SPEED_LIMIT)
        self._high = np.full(2, SPEED_LIMIT)
        self.reset(seed=0)

    def _build_scene(self, additions: tuple) -> None:
        """Compile the scene (with the scene ``additions``, :meth:`scene`), narrow the task's
        joints and build the renderer on it."""
        if additions:
            from lgssm_ppl.tasks.scene.view import compile_scene

            self.model = compile_scene(mujoco.MjSpec.from_file(str(SCENE_XML)), additions)
        else:
            self.model = mujoco.MjModel.from_xml_path(str(SCENE_XML))
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._qpos = np.array([m.jnt_qposadr[m.joint(j).id] for j in JOINTS])
        self._qvel = np.array([m.jnt_dofadr[m.joint(j).id] for j in JOINTS])
        # The robot file keeps the published ±360° limits; the task narrows joints 2 and 3. The
        # stiffest stable limit (time constant of two timesteps) lets a servo pushing at full
        # speed into a wall overshoot it by about 1°, where the default would give 4°.
        for i, lo, hi in zip(MOVED, WORKSPACE_LOW, WORKSPACE_HIGH):
            jid = m.joint(JOINTS[i]).id
            m.jnt_range[jid] = (lo, hi)
            m.jnt_solref[jid] = (2 * m.opt.timestep, 1.0)
        self._act = np.array([m.actuator(j.removesuffix("_joint")).id for j in JOINTS])
        self._substeps = int(round(self.control_period / m.opt.timestep))
        if not np.isclose(self._substeps * m.opt.timestep, self.control_period) \
                or self._substeps != self.substeps:
            raise ValueError(
                f"timestep {m.opt.timestep} does not divide the control period "
                f"{self.control_period} into {self.substeps} physics steps"
            )
        size = self.image_shape[1]
        m.vis.global_.offwidth = max(m.vis.global_.offwidth, size)
        m.vis.global_.offheight = max(m.vis.global_.offheight, size)
        if self._renderer is not None:
            self._renderer.close()
        self._renderer = GrayRenderer(m, size)
        self._camera = m.camera(CAMERA).id
        self._additions = tuple(additions)

    def scene(self, additions: tuple = ()):
        """The UR10's scene (:meth:`Task.scene`): the arm's geoms (every body but the world)
        are the system, centred in the side camera's view with a 0.7 m reach; the floor is in
        view. New ``additions`` rebuild the model (call it before :meth:`reset`)."""
        from lgssm_ppl.tasks.scene.view import SceneView

        if tuple(additions) != self._additions:
            self._build_scene(tuple(additions))
            self.reset(seed=0)
        m = self.model
        arm = np.flatnonzero((m.geom_bodyid > 0) & (m.body_mocapid[m.geom_bodyid] < 0))
        return SceneView(task=self.name, model=m, data=self.data, camera=self._camera,
                         option=None, system_geoms=tuple(int(g) for g in arm),
                         floor_geom=int(m.geom("floor").id), center=_SCENE_CENTER, radius=0.7,
                         substeps=self.substeps)

    def reset(self, seed: int | None = None, state: np.ndarray | None = None) -> None:
        """Start at ``state = (q2, q3, q̇2, q̇3)``, or at a uniform random ``(q2, q3)`` at rest.

        Args:
            seed: seed of the random start, drawn uniformly from the workspace box shrunk by
                ``START_MARGIN`` (``None``: fresh entropy). Ignored when ``state`` is given.
            state: float ``(4,)``; positions must lie in the workspace box, speeds within
                the speed limit.
        """
        mujoco.mj_resetData(self.model, self.data)
        q = HOME.copy()
        qd = np.zeros(6)
        if state is None:
            rng = np.random.default_rng(seed)
            q[MOVED] = rng.uniform(WORKSPACE_LOW + START_MARGIN, WORKSPACE_HIGH - START_MARGIN)
        else:
            state = self._check_state(state)
            q[MOVED] = state[:2]
            qd[MOVED] = state[2:]
        self.data.qpos[self._qpos] = q
        self.data.qvel[self._qvel] = qd
        # Servo targets: the held joints' angles, and the moving joints' current speeds.
        ctrl = q.copy()
        ctrl[MOVED] = qd[MOVED]
        self.data.ctrl[self._act] = ctrl
        mujoco.mj_forward(self.model, self.data)

    def _check_state(self, state) -> np.ndarray:
        state = np.asarray(state, dtype=np.float64)
        if state.shape != (4,):
            raise ValueError(
                f"task 'ur10' expects a state (q2, q3, q2_dot, q3_dot) of shape (4,), got "
                f"{state.shape}; goal_state() and start_configurations() give valid ones"
            )
        if not np.all(np.isfinite(state)):
            raise ValueError(f"task 'ur10' got a non-finite state {state.tolist()}")
        q, qd = state[:2], state[2:]
        if np.any(q < WORKSPACE_LOW) or np.any(q > WORKSPACE_HIGH):
            raise ValueError(
                f"task 'ur10': joint positions {q.tolist()} rad lie outside the workspace box "
                f"[{WORKSPACE_LOW.tolist()}, {WORKSPACE_HIGH.tolist()}]"
            )
        if np.any(np.abs(qd) > SPEED_LIMIT):
            raise ValueError(
                f"task 'ur10': joint speeds {qd.tolist()} rad/s exceed the limit {SPEED_LIMIT}"
            )
        return state

    def step(self, u: np.ndarray) -> None:
        """Hold the commanded joint-2/3 velocities ``u`` (``(2,)`` rad/s) for 0.5 s.

        MuJoCo warnings (instability, contact overflow) are counted, see :meth:`warnings`.
        """
        self.data.ctrl[self._act[MOVED]] = check_action(self, u)
        mujoco.mj_step(self.model, self.data, nstep=self._substeps)

    def warnings(self) -> dict[str, int]:
        """MuJoCo warnings raised since the last reset, by name (empty when none)."""
        return {mujoco.mjtWarning(i).name: int(w.number)
                for i, w in enumerate(self.data.warning) if w.number}

    def render(self) -> np.ndarray:
        """The side camera's view, uint8 ``(H, W)`` grayscale (BT.601 luma)."""
        return self._renderer.render(self.data, self._camera)

    def state(self) -> np.ndarray:
        """``(q2, q3, q̇2, q̇3)``, float64 ``(4,)``, rad and rad/s."""
        return np.concatenate([
            self.data.qpos[self._qpos[MOVED]], self.data.qvel[self._qvel[MOVED]]
        ])

    def joint_positions(self) -> np.ndarray:
        """All six joint angles, float64 ``(6,)`` rad (joints 1..6)."""
        return self.data.qpos[self._qpos].copy()

    def exploration_policy(self, rng: np.random.Generator) -> Callable[[int], np.ndarray]:
        """``u ~ N(0, s² I)`` rad/s held for 3 steps, clipped to ±0.5 rad/s; ``s`` is the
        ``exploration_std`` option (0.2 by default; the released collection script uses 0.1)."""
        return gaussian_exploration(
            rng, self._exploration_std, self._low, self._high, repeat=ACTION_REPEAT,
            rest=self._exploration_rest)

    def goal_state(self) -> np.ndarray:
        """The workspace centre at rest, ``(q2, q3, 0, 0)`` = ``(-90°, -70°, 0, 0)``."""
        return np.concatenate([HOME[MOVED], np.zeros(2)])

    def start_configurations(self) -> np.ndarray:
        """Six start states for control trials, float64 ``(6, 4)``, at rest.

        The paper ran six trials from different start images to one goal image (section IV-B)
        without publishing the configurations; these sit on an ellipse around the goal (semi-axes
        0.3 rad on joint 2, 0.45 rad on joint 3, every 60°), inside the random-start box.
        """
        angles = np.deg2rad(np.arange(0.0, 360.0, 60.0))
        offsets = np.stack([0.3 * np.cos(angles), 0.45 * np.sin(angles)], axis=-1)
        q = self.goal_state()[:2] + offsets
        return np.concatenate([q, np.zeros_like(q)], axis=-1)
