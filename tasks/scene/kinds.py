"""The scene perturbations, registered in :data:`SCENE_PERTURBATIONS` by name.

Each is drawn once per occurrence (:meth:`ScenePerturbation.occurrence`: a path, a light, a
texture) and once per frame (:meth:`ScenePerturbation.frame`: where things are at that frame);
both are JSON records, logged with the frame as what was perturbed. The frame's settings then
edit the scene MuJoCo built from the task's own data (:meth:`ScenePerturbation.edit`), or the
rendered image (:meth:`ScenePerturbation.image`), or ask for renders of the physics steps
before the frame (``blur``). Lengths are in units of the system's reach ``R`` (its
:class:`~lgssm_ppl.tasks.scene.view.SceneView` radius) as seen at the system's depth, so the
same settings mean the same thing in every task's picture.

- ``occluder``: a box, cylinder or capsule on a mocap body between the camera and the system
  (``depth`` of the way from the system to the camera), crossing the view along a straight
  line in a random direction at a random speed, through a point within ``R/2`` of the system's
  centre at the occurrence's middle frame: it covers part or all of the system for a few frames.
- ``lighting``: the headlight (the light at the camera) dimmed or brightened by a gain
  log-uniform beyond 1.3x up to ``gain_max`` and turned by up to ``tilt`` degrees, and a second
  directional light from a random direction that is on at each frame with probability
  ``flicker`` (a switching, flickering light).
- ``camera_shake``: each frame the camera turns about a random axis through its eye by an angle
  of std ``jitter_deg`` and moves by a std of ``jitter_shift`` R, on top of a slow drift that
  turns it by ``drift_deg`` over the occurrence.
- ``distractors``: ``count`` spheres and boxes on mocap bodies 1-2.5 R behind the system,
  moving along straight lines across the background.
- ``texture``: a textured backdrop behind the system and, where the task shows a floor, the
  floor's texture replaced (``surface``): checkerboards, a gradient, random dots, tinted.
- ``motion_blur``: the frame is the mean of renders of the physics steps in the last
  50-100 % (drawn per occurrence) of ``exposure`` of the control period before it
  (``samples`` of them at most), re-simulated
  from the state before the step: a shutter open over that time. A frame with no step before
  it (frame 0) is never blurred.
- ``sensor_noise``: Poisson-Gaussian noise in photon units: a pixel of brightness ``x`` in
  [0, 1] collects ``Poisson(photons x)`` photo-electrons plus read noise ``N(0, read_noise²)``,
  read back as ``clip(count / photons, 0, 1)``.
"""
from __future__ import annotations

import numpy as np

from lgssm_ppl.plugins import Registry
from lgssm_ppl.tasks.scene.params import Param, check_params
from lgssm_ppl.tasks.scene.view import PERTURBATION_GROUP, SceneAddition, scene_geoms

__all__ = ["SCENE_PERTURBATIONS", "ScenePerturbation", "Context"]

SCENE_PERTURBATIONS = Registry("scene perturbation", "lgssm_ppl.scene_perturbations",
                               ["lgssm_ppl.tasks.scene.kinds"])
"""Scene perturbation classes by kind (the built-in ones are
:data:`lgssm_ppl.tasks.corruptions.SCENE_KINDS`)."""

_SHAPES = ("box", "cylinder", "capsule")
_N_DISTRACTORS = 8  # bodies the distractors' addition compiles (the most ``count`` allows)
_N_TEXTURES = 4


class Context:
    """What the hooks of one episode's plan see: the task's scene ``view``, the camera
    ``pose`` (:class:`~lgssm_ppl.tasks.scene.view.CameraPose`) and the system's ``center``
    and ``radius`` ``R``."""

    def __init__(self, view, pose):
        self.view, self.pose = view, pose
        self.center = np.asarray(view.center, dtype=np.float64)
        self.radius = float(view.radius)
        self.distance = pose.depth_of(self.center)

    def point(self, lateral, depth: float) -> np.ndarray:
        """The world point ``depth`` of the way from the system's centre to the camera (< 0:
        behind the system), offset sideways by ``lateral = (x, y)`` R as seen there."""
        p = self.pose
        scale = (1.0 - depth) * self.radius  # the same apparent size at any depth
        base = self.center + depth * (p.pos - self.center)
        return base + scale * (lateral[0] * p.right + lateral[1] * p.up)

    def frame_rotation(self, roll: float = 0.0) -> np.ndarray:
        """Rotation whose columns are the camera's right, forward and up turned by ``roll``
        rad about forward."""
        p = self.pose
        c, s = np.cos(roll), np.sin(roll)
        right, up = c * p.right + s * p.up, -s * p.right + c * p.up
        return np.column_stack([right, p.forward, up])

    def park(self, g) -> None:
        """Move scene geom ``g`` behind the camera, out of view."""
        g.pos[:] = self.pose.pos - 10.0 * self.pose.forward
        g.size[:] = 1e-3


def _set(g, pos, mat, size, gray: float) -> None:
    g.pos[:] = pos
    g.mat[:] = np.asarray(mat).reshape(np.shape(g.mat))
    g.size[:] = size
    g.rgba[:] = (gray, gray, gray, 1.0)


def _rotate(v: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    """``v`` turned by ``angle`` rad about unit ``axis`` (Rodrigues)."""
    return (v * np.cos(angle) + np.cross(axis, v) * np.sin(angle)
            + axis * np.dot(axis, v) * (1.0 - np.cos(angle)))


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def _mocap(spec, name: str):
    return spec.worldbody.add_body(name=name, mocap=True)


def _geom(body, name: str, kind: str, **kw):
    import mujoco

    return body.add_geom(name=name, type=getattr(mujoco.mjtGeom, f"mjGEOM_{kind.upper()}"),
                         size=[0.05, 0.05, 0.05], group=PERTURBATION_GROUP, contype=0,
                         conaffinity=0, mass=0, **kw)


class ScenePerturbation:
    """A scene perturbation kind; subclasses set ``name``, ``params``, ``pairs`` and the hooks
    they need (the defaults leave the scene and the image as they are)."""

    name: str = ""
    params: tuple = ()
    pairs: tuple = ()  # (low, high) parameter names with low <= high
    blur: bool = False  # the frame averages renders of the physics steps before it
    first_frame: int = 0  # earliest frame the kind can perturb

    def check(self, given: dict) -> tuple:
        """Sorted ``(name, value)`` pairs of this kind's parameters (see :func:`check_params`)."""
        return check_params(self.name, self.params, given, self.pairs)

    def additions(self) -> tuple:
        """The :class:`SceneAddition` s the kind draws with (compiled into the task's model)."""
        return ()

    def require(self, view, p: dict) -> None:
        """A ``ValueError`` naming the task when its scene lacks what the kind needs."""

    def occurrence(self, p: dict, ctx: Context, rng: np.random.Generator) -> dict:
        return {}

    def frame(self, p: dict, ctx: Context, occ: dict, i: int, D: int,
              rng: np.random.Generator) -> dict:
        """Frame ``i`` of an occurrence of ``D`` frames: its JSON settings."""
        return dict(occ)

    def edit(self, p: dict, ctx: Context, settings: dict, scene) -> None:
        """Edit the built ``mujoco.MjvScene`` before it is rendered."""

    def image(self, p: dict, settings: dict, gray: np.ndarray,
              rng: np.random.Generator) -> np.ndarray:
        """The rendered float luma ``(H, W)`` in [0, 255] after the sensor."""
        return gray


def _build_occluder(spec) -> None:
    body = _mocap(spec, "perturb_occluder")
    for shape in _SHAPES:
        _geom(body, f"perturb_occluder_{shape}", shape)


@SCENE_PERTURBATIONS.register("occluder")
class Occluder(ScenePerturbation):
    name = "occluder"
    params = (
        Param("shape", "any", "the occluder's shape", choices=("any",) + _SHAPES),
        Param("size_min", 0.3, "smallest half-width, in R", 0.0, 3.0, low_open=True),
        Param("size_max", 0.7, "largest half-width, in R", 0.0, 3.0, low_open=True),
        Param("speed_min", 0.15, "slowest speed, in R per frame", 0.0, 5.0, low_open=True),
        Param("speed_max", 0.5, "fastest speed, in R per frame", 0.0, 5.0, low_open=True),
        Param("depth_min", 0.3, "nearest to the system, as the share of the way to the camera",
              0.0, 0.95, low_open=True),
        Param("depth_max", 0.7, "nearest to the camera, as the share of the way to it",
              0.0, 0.95, low_open=True),
    )
    pairs = (("size_min", "size_max"), ("speed_min", "speed_max"), ("depth_min", "depth_max"))

    def additions(self):
        return (SceneAddition("occluder", _build_occluder),)

    def occurrence(self, p, ctx, rng):
        shape = _SHAPES[int(rng.integers(3))] if p["shape"] == "any" else p["shape"]
        angle = rng.uniform(0.0, 2.0 * np.pi)
        return {"shape": shape, "half_width": rng.uniform(p["size_min"], p["size_max"]),
                "aspect": rng.uniform(1.0, 2.0), "depth": rng.uniform(p["depth_min"], p["depth_max"]),
                "through": rng.uniform(-0.5, 0.5, 2).tolist(),
                "direction": [float(np.cos(angle)), float(np.sin(angle))],
                "speed": rng.uniform(p["speed_min"], p["speed_max"]),
                "roll": rng.uniform(-0.5, 0.5), "gray": rng.uniform(0.05, 0.95)}

    def frame(self, p, ctx, occ, i, D, rng):
        t = i - 0.5 * (D - 1)
        lateral = np.asarray(occ["through"]) + t * occ["speed"] * np.asarray(occ["direction"])
        return {**occ, "lateral": lateral.tolist(),
                "pos": ctx.point(lateral, occ["depth"]).tolist()}

    def edit(self, p, ctx, settings, scene):
        index = scene_geoms(scene)
        scale = (1.0 - settings["depth"]) * ctx.radius
        w = settings["half_width"] * scale
        length = w * settings["aspect"]
        for shape in _SHAPES:
            g = scene.geoms[index[ctx.view.geom_id(f"perturb_occluder_{shape}", self.name)]]
            if shape != settings["shape"]:
                ctx.park(g)
                continue
            size = (w, 0.3 * w, length) if shape == "box" else (w, w, length)
            _set(g, settings["pos"], ctx.frame_rotation(settings["roll"]), size, settings["gray"])


@SCENE_PERTURBATIONS.register("lighting")
class Lighting(ScenePerturbation):
    name = "lighting"
    params = (
        Param("gain_max", 2.5, "the largest headlight gain (its inverse the smallest)", 1.3, 10.0,
              low_open=True),
        Param("tilt", 25.0, "the most the headlight turns, in degrees", 0.0, 80.0),
        Param("flicker", 0.5, "probability the second light is on at a frame", 0.0, 1.0),
        Param("flicker_level", 0.8, "the second light's diffuse intensity", 0.0, 3.0),
    )

    def require(self, view, p):
        if not view.model.vis.headlight.active:
            raise ValueError(f"task {view.task!r}: its scene has no headlight (visual/headlight "
                             f"active=0), which perturbation 'lighting' changes")

    def occurrence(self, p, ctx, rng):
        gain = float(np.exp(rng.choice([-1.0, 1.0]) * rng.uniform(np.log(1.3), np.log(p["gain_max"]))))
        axis = _unit(rng.normal(size=3))
        towards = _unit([rng.uniform(-1, 1), rng.uniform(-1, 1), -1.0])
        return {"headlight_gain": gain, "tilt_axis": axis.tolist(),
                "tilt_deg": rng.uniform(0.0, p["tilt"]), "flicker_dir": towards.tolist()}

    def frame(self, p, ctx, occ, i, D, rng):
        return {**occ, "flicker_on": bool(rng.random() < p["flicker"])}

    def edit(self, p, ctx, settings, scene):
        gain = settings["headlight_gain"]
        for j in range(scene.nlight):
            light = scene.lights[j]
            if light.headlight:
                light.diffuse[:] = np.asarray(light.diffuse) * gain
                light.ambient[:] = np.asarray(light.ambient) * gain
                light.dir[:] = _rotate(np.asarray(light.dir, dtype=np.float64),
                                       np.asarray(settings["tilt_axis"]),
                                       np.deg2rad(settings["tilt_deg"]))
        if settings["flicker_on"] and scene.nlight < len(scene.lights):
            import mujoco

            light = scene.lights[scene.nlight]
            scene.nlight += 1
            light.headlight, light.castshadow = 0, 0
            light.type = mujoco.mjtLightType.mjLIGHT_DIRECTIONAL
            light.dir[:] = settings["flicker_dir"]
            light.pos[:] = ctx.center - 3.0 * np.asarray(settings["flicker_dir"])
            light.diffuse[:] = p["flicker_level"]
            light.ambient[:] = 0.0
            light.specular[:] = 0.0
            light.attenuation[:] = (1.0, 0.0, 0.0)


@SCENE_PERTURBATIONS.register("camera_shake")
class CameraShake(ScenePerturbation):
    name = "camera_shake"
    params = (
        Param("jitter_deg", 1.0, "std of the per-frame turn, in degrees", 0.0, 10.0),
        Param("jitter_shift", 0.03, "std of the per-frame move, in R", 0.0, 1.0),
        Param("drift_deg", 2.0, "the slow turn over an occurrence, in degrees", 0.0, 30.0),
    )

    def occurrence(self, p, ctx, rng):
        return {"drift_axis": _unit(rng.normal(size=3)).tolist()}

    def frame(self, p, ctx, occ, i, D, rng):
        return {**occ, "drift_deg": p["drift_deg"] * (i + 1) / D,
                "jitter_axis": _unit(rng.normal(size=3)).tolist(),
                "jitter_deg": float(rng.normal(0.0, p["jitter_deg"])) if p["jitter_deg"] else 0.0,
                "shift": (rng.normal(0.0, 1.0, 2) * p["jitter_shift"] * ctx.radius).tolist()}

    def edit(self, p, ctx, settings, scene):
        pose = ctx.pose
        shift = settings["shift"][0] * pose.right + settings["shift"][1] * pose.up
        turns = [(np.asarray(settings["drift_axis"]), np.deg2rad(settings["drift_deg"])),
                 (np.asarray(settings["jitter_axis"]), np.deg2rad(settings["jitter_deg"]))]

        def move(pos, forward, up):
            pos = np.asarray(pos, dtype=np.float64)
            forward, up = np.asarray(forward, np.float64), np.asarray(up, np.float64)
            offset = pos - pose.pos  # each eye about the mean eye
            for axis, angle in turns:
                forward, up, offset = (_rotate(v, axis, angle) for v in (forward, up, offset))
            return pose.pos + offset + shift, forward, up

        for cam in scene.camera:
            cam.pos[:], cam.forward[:], cam.up[:] = move(cam.pos, cam.forward, cam.up)
        for j in range(scene.nlight):  # the headlight is fixed to the camera
            light = scene.lights[j]
            if light.headlight:
                light.pos[:], light.dir[:], _ = move(light.pos, light.dir, pose.up)


def _build_distractors(spec) -> None:
    for j in range(_N_DISTRACTORS):
        body = _mocap(spec, f"perturb_distractor_{j}")
        _geom(body, f"perturb_distractor_{j}_sphere", "sphere")
        _geom(body, f"perturb_distractor_{j}_box", "box")


@SCENE_PERTURBATIONS.register("distractors")
class Distractors(ScenePerturbation):
    name = "distractors"
    params = (
        Param("count", 3, "moving objects", 1, _N_DISTRACTORS, integer=True),
        Param("size_min", 0.15, "smallest half-width, in R", 0.0, 2.0, low_open=True),
        Param("size_max", 0.4, "largest half-width, in R", 0.0, 2.0, low_open=True),
        Param("speed_max", 0.3, "fastest speed, in R per frame", 0.0, 5.0, low_open=True),
    )
    pairs = (("size_min", "size_max"),)

    def additions(self):
        return (SceneAddition("distractors", _build_distractors),)

    def occurrence(self, p, ctx, rng):
        objects = []
        for _ in range(p["count"]):
            angle = rng.uniform(0.0, 2.0 * np.pi)
            speed = rng.uniform(0.05, 1.0) * p["speed_max"]
            objects.append({"shape": "sphere" if rng.random() < 0.5 else "box",
                            "half_width": rng.uniform(p["size_min"], p["size_max"]),
                            "behind": rng.uniform(1.0, 2.5),
                            "start": [rng.uniform(-1.6, 1.6), rng.uniform(-1.2, 1.2)],
                            "velocity": [speed * np.cos(angle), speed * np.sin(angle)],
                            "gray": rng.uniform(0.2, 1.0)})
        return {"objects": objects}

    def frame(self, p, ctx, occ, i, D, rng):
        out = []
        for o in occ["objects"]:
            depth = -o["behind"] * ctx.radius / ctx.distance
            lateral = np.asarray(o["start"]) + i * np.asarray(o["velocity"])
            out.append({**o, "depth": depth, "pos": ctx.point(lateral, depth).tolist()})
        return {"objects": out}

    def edit(self, p, ctx, settings, scene):
        index = scene_geoms(scene)
        for j in range(_N_DISTRACTORS):
            o = settings["objects"][j] if j < len(settings["objects"]) else None
            for shape in ("sphere", "box"):
                g = scene.geoms[index[ctx.view.geom_id(f"perturb_distractor_{j}_{shape}", self.name)]]
                if o is None or o["shape"] != shape:
                    ctx.park(g)
                    continue
                w = o["half_width"] * (1.0 - o["depth"]) * ctx.radius
                _set(g, o["pos"], ctx.frame_rotation(), (w, w, w), o["gray"])


def _build_textures(spec) -> None:
    import mujoco

    builtin, tex2d = mujoco.mjtBuiltin, mujoco.mjtTexture.mjTEXTURE_2D
    looks = [dict(builtin=builtin.mjBUILTIN_CHECKER, rgb1=[0.9] * 3, rgb2=[0.15] * 3),
             dict(builtin=builtin.mjBUILTIN_GRADIENT, rgb1=[1.0] * 3, rgb2=[0.0] * 3),
             dict(builtin=builtin.mjBUILTIN_FLAT, rgb1=[0.35] * 3, rgb2=[0.35] * 3,
                  mark=mujoco.mjtMark.mjMARK_RANDOM, random=0.25, markrgb=[1.0] * 3),
             dict(builtin=builtin.mjBUILTIN_CHECKER, rgb1=[0.6] * 3, rgb2=[0.3] * 3,
                  mark=mujoco.mjtMark.mjMARK_EDGE, markrgb=[1.0] * 3)]
    for j, look in enumerate(looks):
        spec.add_texture(name=f"perturb_texture_{j}", type=tex2d, width=64, height=64, **look)
        material = spec.add_material(name=f"perturb_material_{j}")
        material.textures[int(mujoco.mjtTextureRole.mjTEXROLE_RGB)] = f"perturb_texture_{j}"
    body = _mocap(spec, "perturb_backdrop")
    _geom(body, "perturb_backdrop", "box", material="perturb_material_0")


@SCENE_PERTURBATIONS.register("texture")
class Texture(ScenePerturbation):
    name = "texture"
    params = (
        Param("surface", "both", "what is retextured: the backdrop, the floor, or both (the "
              "floor where the task shows one)", choices=("both", "backdrop", "floor")),
        Param("behind", 1.5, "the backdrop's distance behind the system's centre, in R",
              0.5, 10.0),
    )

    def additions(self):
        return (SceneAddition("texture", _build_textures),)

    def require(self, view, p):
        if p["surface"] == "floor" and view.floor_geom is None:
            raise ValueError(f"task {view.task!r} shows no floor, which perturbation 'texture' "
                             "with surface=floor retextures; use surface=backdrop (or both)")

    def occurrence(self, p, ctx, rng):
        return {"material": int(rng.integers(_N_TEXTURES)), "tint": rng.uniform(0.5, 1.0),
                "repeat": rng.uniform(2.0, 6.0), "floor_material": int(rng.integers(_N_TEXTURES))}

    def edit(self, p, ctx, settings, scene):
        import mujoco

        model = ctx.view.model
        index = scene_geoms(scene)

        def paint(g, material: int) -> None:
            mid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MATERIAL, f"perturb_material_{material}")
            g.matid = mid
            g.texid = int(model.mat_texid[mid, int(mujoco.mjtTextureRole.mjTEXROLE_RGB)])
            g.texrepeat[:] = settings["repeat"]
            g.rgba[:] = (settings["tint"],) * 3 + (1.0,)

        g = scene.geoms[index[ctx.view.geom_id("perturb_backdrop", self.name)]]
        if p["surface"] == "floor":
            ctx.park(g)
        else:
            behind = p["behind"] * ctx.radius
            depth = ctx.distance + behind
            half = 1.3 * ctx.pose.tan_half * depth
            pose = ctx.pose
            g.pos[:] = ctx.center + behind * pose.forward
            g.mat[:] = ctx.frame_rotation().reshape(np.shape(g.mat))
            g.size[:] = (half, 0.05, half)
            paint(g, settings["material"])
        if p["surface"] != "backdrop" and ctx.view.floor_geom is not None:
            floor = index.get(int(ctx.view.floor_geom))
            if floor is not None:
                paint(scene.geoms[floor], settings["floor_material"])


@SCENE_PERTURBATIONS.register("motion_blur")
class MotionBlur(ScenePerturbation):
    name = "motion_blur"
    params = (
        Param("exposure", 1.0, "share of the control period the shutter is open", 0.0, 1.0,
              low_open=True),
        Param("samples", 8, "renders averaged at most", 2, 64, integer=True),
    )
    blur = True
    first_frame = 1

    def occurrence(self, p, ctx, rng):
        # the shutter of each occurrence stays open for between half and all of ``exposure``
        return {"exposure": rng.uniform(0.5, 1.0) * p["exposure"], "samples": p["samples"]}


@SCENE_PERTURBATIONS.register("sensor_noise")
class SensorNoise(ScenePerturbation):
    name = "sensor_noise"
    params = (
        Param("photons", 40.0, "photo-electrons a white pixel collects", 1.0, 1e6),
        Param("read_noise", 2.0, "std of the read-out noise, in electrons", 0.0, 1e3),
    )

    def occurrence(self, p, ctx, rng):
        return {"photons": p["photons"], "read_noise": p["read_noise"]}

    def image(self, p, settings, gray, rng):
        photons = p["photons"]
        count = rng.poisson(np.clip(gray, 0.0, 255.0) / 255.0 * photons).astype(np.float64)
        if p["read_noise"] > 0:
            count = count + rng.normal(0.0, p["read_noise"], gray.shape)
        return np.clip(count / photons, 0.0, 1.0) * 255.0
