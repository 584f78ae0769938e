"""What a MuJoCo task shows its scene perturbations, and the renderer that draws them.

A task that renders with MuJoCo implements :meth:`lgssm_ppl.tasks.base.Task.scene`: given the
:class:`SceneAddition` s a perturbation needs (mocap bodies for an occluder, textures for a
backdrop), it compiles them into its model (:func:`compile_scene`, before any episode starts)
and returns a :class:`SceneView`: its model and data, its camera and render options, which
geoms are the system, and where the system is.

Everything a perturbation adds sits in geom group :data:`PERTURBATION_GROUP`, which MuJoCo's
default render options and the tasks' own do not draw: the task's own frame (the clean one) is
the frame of the model without the additions. Additions are mocap bodies with geoms that
neither collide nor weigh anything, so the dynamics are those of the model without them; the
compiled model keeps the base model's statistics (extent, centre, mean sizes), which set the
camera's clipping planes and the solver's scaling.

:class:`SceneRenderer` draws a perturbed frame from the task's own data: it builds the scene
as the task's renderer does, hands it to the perturbation to edit (geom poses, lights, the
camera), and renders it with the same settings and the same grayscale conversion; it also
renders MuJoCo's segmentation, which says which pixels show the system.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Callable

import numpy as np

__all__ = ["PERTURBATION_GROUP", "SceneAddition", "SceneView", "SceneRenderer", "compile_scene",
           "CameraPose", "scene_renderer", "scene_geoms"]

PERTURBATION_GROUP = 3
"""Geom group of everything a perturbation adds (MuJoCo's default options draw groups 0-2)."""

_STAT_FIELDS = ("extent", "center", "meansize", "meanmass", "meaninertia")


@dataclass(frozen=True)
class SceneAddition:
    """Elements one perturbation kind adds to a task's model before it is compiled.

    Attributes:
        name: unique name (the kind's); additions are compared by name and builder.
        build: ``build(spec)`` adds bodies, geoms, textures, materials to a ``mujoco.MjSpec``;
            every geom it adds must be in :data:`PERTURBATION_GROUP` with ``contype`` and
            ``conaffinity`` 0 and no mass, on a mocap body.
    """

    name: str
    build: Callable


def compile_scene(spec, additions: tuple) -> object:
    """``spec`` compiled with ``additions`` (a ``mujoco.MjModel``), keeping the statistics of
    the model without them; no additions: the spec compiled as it is."""
    base = spec.compile()
    if not additions:
        return base
    for addition in additions:
        addition.build(spec)
    model = spec.compile()
    for name in _STAT_FIELDS:
        value = getattr(base.stat, name)
        if np.ndim(value):
            getattr(model.stat, name)[:] = value
        else:
            setattr(model.stat, name, value)
    return model


@dataclass(frozen=True)
class SceneView:
    """A MuJoCo task's scene as its perturbations see it (:meth:`Task.scene`).

    Attributes:
        task: the task's name (for error messages).
        model, data: the task's ``mujoco.MjModel`` and ``mujoco.MjData``; perturbations read
            them and never write them.
        camera: what the task renders with: a camera id or a ``mujoco.MjvCamera``.
        option: the task's ``mujoco.MjvOption`` (``None``: MuJoCo's default).
        system_geoms: geom ids of the system (the segmentation's "system pixels").
        floor_geom: id of a floor the camera shows, or ``None``.
        center: ``(3,)`` world point at the middle of the system's reach, in m.
        radius: the system's reach around ``center``, in m.
        substeps: physics steps per control step (:attr:`Task.substeps`).
    """

    task: str
    model: object
    data: object
    camera: object
    option: object
    system_geoms: tuple
    floor_geom: int | None
    center: tuple
    radius: float
    substeps: int

    def geom_id(self, name: str, kind: str) -> int:
        """The id of geom ``name`` of the additions of ``kind``; a ``ValueError`` naming the
        task when its model lacks it (the task did not compile ``kind``'s additions)."""
        import mujoco

        gid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, name)
        if gid < 0:
            raise ValueError(f"task {self.task!r}: its scene has no geom {name!r}, which "
                             f"perturbation {kind!r} draws; the task's scene(additions) must "
                             f"compile the kind's additions into its model")
        return int(gid)


@dataclass(frozen=True)
class CameraPose:
    """The camera as rendered: eye ``pos``, unit ``forward`` and ``up``, ``right`` (world),
    and ``tan_half`` the tangent of half the vertical field of view."""

    pos: np.ndarray
    forward: np.ndarray
    up: np.ndarray
    right: np.ndarray
    tan_half: float

    def depth_of(self, point) -> float:
        """Distance of ``point`` in front of the camera, along ``forward``, in m."""
        return float(np.dot(np.asarray(point) - self.pos, self.forward))


class SceneRenderer:
    """A second ``mujoco.Renderer`` on a task's model that draws what the task's renderer
    draws plus what a perturbation puts in the scene.

    Its settings are the tasks' :class:`~lgssm_ppl.tasks.base.GrayRenderer`'s (shadows,
    reflections and skybox off) and so is its conversion (BT.601 luma, rounded): a scene left
    unedited gives the task's own frame.
    """

    def __init__(self, view: SceneView, size: int):
        import mujoco

        from lgssm_ppl.tasks.gl import start_renderer

        self._renderer = start_renderer(view.model, size, size)
        for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION,
                     mujoco.mjtRndFlag.mjRND_SKYBOX):
            self._renderer.scene.flags[flag] = 0
        self._rgb = np.empty((size, size, 3), dtype=np.uint8)
        self.bind(view)

    def bind(self, view: SceneView) -> None:
        """Draw ``view`` (of the same model) from now on."""
        import mujoco

        self.view = view
        self._clean_option = mujoco.MjvOption() if view.option is None else view.option
        self._option = copy.deepcopy(self._clean_option)
        self._option.geomgroup[PERTURBATION_GROUP] = 1
        self._system = np.asarray(view.system_geoms, dtype=np.int64)

    @property
    def scene(self):
        return self._renderer.scene

    def camera_pose(self, data=None) -> CameraPose:
        """The camera as the task renders ``data`` (default: the task's data)."""
        self._renderer.update_scene(self.view.data if data is None else data, self.view.camera,
                                    self._clean_option)
        import mujoco

        cam = mujoco.mjv_averageCamera(self._renderer.scene.camera[0],
                                       self._renderer.scene.camera[1])
        forward = np.array(cam.forward, dtype=np.float64)
        up = np.array(cam.up, dtype=np.float64)
        return CameraPose(np.array(cam.pos, dtype=np.float64), forward, up,
                          np.cross(forward, up), float(cam.frustum_top / cam.frustum_near))

    def render(self, data, edit: Callable | None = None) -> np.ndarray:
        """``data`` drawn with the additions shown and ``edit(scene)`` applied to the built
        scene; float32 ``(H, W)`` luma in [0, 255] (not rounded)."""
        self._renderer.update_scene(data, self.view.camera, self._option)
        if edit is not None:
            edit(self._renderer.scene)
        self._renderer.render(out=self._rgb)
        from lgssm_ppl.tasks.base import LUMA

        return self._rgb @ LUMA

    def system_mask(self, data) -> np.ndarray:
        """bool ``(H, W)``: the pixels MuJoCo's segmentation gives to the system's geoms in the
        task's own (unperturbed) view of ``data``."""
        import mujoco

        self._renderer.update_scene(data, self.view.camera, self._clean_option)
        self._renderer.enable_segmentation_rendering()
        try:
            seg = self._renderer.render()
        finally:
            self._renderer.disable_segmentation_rendering()
        return (seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)) & np.isin(seg[..., 0], self._system)

    def close(self) -> None:
        self._renderer.close()


_RENDERERS: dict = {}  # (id(model), size) -> (model, SceneRenderer) of the last few models
_KEPT = 4


def scene_renderer(view: SceneView, size: int) -> SceneRenderer:
    """A :class:`SceneRenderer` for ``view``, reused across episodes of the same model (a
    renderer's start uploads the model's textures: seconds for dm-control's); the renderers
    of models older than the last few are closed."""
    key = (id(view.model), int(size))
    hit = _RENDERERS.get(key)
    if hit is not None and hit[0] is view.model:
        hit[1].bind(view)
        return hit[1]
    renderer = SceneRenderer(view, size)
    _RENDERERS[key] = (view.model, renderer)
    while len(_RENDERERS) > _KEPT:
        oldest = next(iter(_RENDERERS))
        _RENDERERS.pop(oldest)[1].close()
    return renderer


def scene_geoms(scene) -> dict:
    """geom id -> index in ``scene.geoms`` of the scene's model geoms."""
    import mujoco

    geom = int(mujoco.mjtObj.mjOBJ_GEOM)
    return {int(scene.geoms[i].objid): i for i in range(scene.ngeom)
            if int(scene.geoms[i].objtype) == geom}
