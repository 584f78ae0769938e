"""The coordinates of a MuJoCo model's physics state ``(qpos, qvel, act)``: one name, unit and
wrap flag per entry, read from the model's joints.

A slide joint is one position in m and one velocity in m/s; a hinge one angle in rad and one
angular velocity in rad/s, and its angle wraps (is periodic on the circle) unless the joint is
limited to a range; a ball joint a unit quaternion (4 entries, no unit) and 3 angular
velocities; a free joint a position (3, m), a quaternion (4) and 6 velocities. Each entry is
named after its joint (``hinge_1``, ``root_qw``, ``root_vx``, ...), velocities with ``_vel``
where the position's name is the joint's own. Actuator activations follow as ``act_N``.
"""
from __future__ import annotations

import re

import numpy as np

from lgssm_ppl.tasks.base import Coordinate

__all__ = ["state_coordinates", "probe_tolerance", "wrap_periodic"]

_FREE, _BALL, _SLIDE, _HINGE = 0, 1, 2, 3  # mujoco.mjtJoint


def _identifier(name: str, j: int) -> str:
    name = re.sub(r"\W", "_", name) if name else f"joint{j}"
    return name if name.isidentifier() else f"joint_{name}"


def state_coordinates(model, activations: bool = True) -> tuple[Coordinate, ...]:
    """One :class:`~lgssm_ppl.tasks.base.Coordinate` per entry of ``concatenate([qpos, qvel,
    act])`` of the ``mujoco.MjModel`` ``model``, in that order (``act`` left out with
    ``activations=False``)."""
    positions: list[Coordinate] = []
    velocities: list[Coordinate] = []
    for j in range(model.njnt):
        name = _identifier(model.joint(j).name, j)
        kind = int(model.jnt_type[j])
        if kind == _FREE:
            positions += [Coordinate(f"{name}_{a}", "m") for a in "xyz"]
            positions += [Coordinate(f"{name}_q{a}", "1") for a in "wxyz"]
            velocities += [Coordinate(f"{name}_v{a}", "m/s", position=False) for a in "xyz"]
            velocities += [Coordinate(f"{name}_w{a}", "rad/s", position=False) for a in "xyz"]
        elif kind == _BALL:
            positions += [Coordinate(f"{name}_q{a}", "1") for a in "wxyz"]
            velocities += [Coordinate(f"{name}_w{a}", "rad/s", position=False) for a in "xyz"]
        elif kind == _SLIDE:
            positions.append(Coordinate(name, "m"))
            velocities.append(Coordinate(f"{name}_vel", "m/s", position=False))
        else:
            positions.append(Coordinate(name, "rad", periodic=not bool(model.jnt_limited[j])))
            velocities.append(Coordinate(f"{name}_vel", "rad/s", position=False))
    if len(positions) != model.nq or len(velocities) != model.nv:
        raise ValueError(f"MuJoCo model: joints give {len(positions)} positions and "
                         f"{len(velocities)} velocities, but nq={model.nq}, nv={model.nv}")
    acts = [Coordinate(f"act_{i}", "1", position=False) for i in range(model.na)] \
        if activations else []
    return tuple(positions + velocities + acts)


def probe_tolerance(coordinate: Coordinate) -> float | None:
    """The state probe's tolerance for a position ``coordinate`` by its unit: 0.2 rad (the
    pendulum's), 0.1 m (a tenth of a suite model's metre scale); ``None`` for a unit a single
    frame does not show as such (a quaternion entry)."""
    return {"rad": 0.2, "m": 0.1}.get(coordinate.unit) if coordinate.position else None


def wrap_periodic(state: np.ndarray, periodic: np.ndarray) -> np.ndarray:
    """``state`` with its ``periodic`` (bool mask) entries wrapped to [-π, π)."""
    state = np.array(state, dtype=np.float64)
    state[periodic] = (state[periodic] + np.pi) % (2.0 * np.pi) - np.pi
    return state
