"""A TASKS plugin: a block on a rail, pushed by a bounded force, seen by a fixed camera.

Ground truth ``(position, velocity)``; the control is the force in N. With the package
installed, ``lgssm collect slider --episodes 8`` writes MCAP episodes of it and
``lgssm train RECIPE`` with ``data.task="slider"`` learns its dynamics from the frames.
"""
from __future__ import annotations

import mujoco
import numpy as np

from lgssm_ppl.tasks.base import (ControlReport, Coordinate, GrayRenderer, ProbeSpec, Task,
                                  check_action, gaussian_exploration)

_MJCF = """
<mujoco model="slider">
  <option timestep="0.01"/>
  <worldbody>
    <light pos="0 -1 2" dir="0 0.5 -1"/>
    <camera name="front" pos="0 -1.2 0" xyaxes="1 0 0 0 0 1"/>
    <geom name="rail" type="box" size="0.5 0.01 0.01" rgba="0.5 0.5 0.5 1"/>
    <body name="block">
      <joint name="slide" type="slide" axis="1 0 0" range="-0.4 0.4" limited="true" damping="0.5"/>
      <geom type="box" size="0.06 0.06 0.06" mass="0.5" rgba="1 1 1 1"/>
    </body>
  </worldbody>
  <actuator>
    <motor joint="slide" gear="1" ctrlrange="-1 1" ctrllimited="true"/>
  </actuator>
</mujoco>
"""
_SUBSTEPS = 5  # 0.05 s per control step


class SliderTask(Task):
    """A block pushed along a 0.8 m rail by a force in [-1, 1] N, 0.05 s per step.

    Args:
        image_size: side of the square grayscale frame in pixels.
    """

    # required: the registry name, the control's size, the ground-truth state's coordinates
    # (name, unit, whether it wraps, whether it is a position), the timing
    name = "slider"
    action_dim = 1
    coordinates = (Coordinate("position", "m"),
                   Coordinate("velocity", "m/s", position=False))
    control_period = _SUBSTEPS * 0.01
    substeps = _SUBSTEPS
    episode_length = 32
    # optional: frames lgssm evaluate predicts, what its state probe reads from one frame (the
    # position; the velocity needs two) and within what error, what lgssm control reports
    evaluation_horizon = 10
    probe = ProbeSpec(reads=("position",), tolerance=(0.02,))
    control = ControlReport(kind="reach")

    def __init__(self, image_size: int = 64, **options):
        super().__init__(image_size, **options)
        self._model = mujoco.MjModel.from_xml_string(_MJCF)
        self._data = mujoco.MjData(self._model)
        self._low = self._model.actuator_ctrlrange[:, 0].astype(np.float64).copy()
        self._high = self._model.actuator_ctrlrange[:, 1].astype(np.float64).copy()
        self._model.vis.quality.offsamples = 0  # read when the framebuffer is made
        self._renderer = GrayRenderer(self._model, self.image_shape[-1])
        self.reset(seed=0)

    def reset(self, seed: int | None = None, state: np.ndarray | None = None) -> None:
        if state is None:
            rng = np.random.default_rng(seed)
            state = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.2)])
        state = np.asarray(state, dtype=np.float64)
        if state.shape != (2,) or not np.all(np.isfinite(state)):
            raise ValueError(f"slider state: expected finite (position, velocity), got {state!r}")
        mujoco.mj_resetData(self._model, self._data)
        self._data.qpos[0], self._data.qvel[0] = state
        mujoco.mj_forward(self._model, self._data)

    def step(self, u: np.ndarray) -> None:
        self._data.ctrl[:] = check_action(self, u)
        for _ in range(_SUBSTEPS):
            mujoco.mj_step(self._model, self._data)

    def render(self) -> np.ndarray:
        return self._renderer.render(self._data, "front")

    def state(self) -> np.ndarray:
        return np.array([self._data.qpos[0], self._data.qvel[0]], dtype=np.float64)

    def exploration_policy(self, rng: np.random.Generator):
        # the paper's exploration: zero-mean Gaussian forces held for 3 steps
        return gaussian_exploration(rng, 0.5 * (self._high - self._low), self._low, self._high,
                                    repeat=3)

    def goal_state(self) -> np.ndarray:
        """The block at rest in the middle of the rail."""
        return np.zeros(2)
