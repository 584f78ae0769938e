"""Image corruptions applied to what the model sees, never to the simulator (section IV).

Kinds, on a uint8 ``(H, W)`` frame ``x`` scaled to [0, 1]; a parameter left ``None`` takes the
kind's default (in brackets), sizes in pixels of a 64-px frame scale with the image:

- ``noise``: ``clip(x + ε, 0, 1)``, ``ε ~ N(noise_mean, noise_std²)`` per pixel (default N(0, 0.25²)).
- ``abs_noise``: ``clip(x + |ε|, 0, 1)``, the authors' released variant (default ``|N(0.25, 0.25²)|``).
- ``obstruction``: a white rectangle with sides in [``min_side``, ``max_side``] px whose top-left
  corner is offset by [0, ``max_offset``] px from the image's (released code: 12-47 and 0-23 px).
- ``occlusion_black``, ``occlusion_grey``: the same rectangle in black (0) or mid grey (128):
  occluders darker than, or as bright as the mean of, the scene.
- ``drop``: an all-black frame (a dropped camera frame).
- Optics: ``blur``: Gaussian blur of std ``radius`` [1.5 px at 32 px]; ``defocus``: mean over a
  disk of ``radius`` [2.5 px at 32 px] (an out-of-focus lens).
- Exposure: ``overexpose``: ``clip(gain x + offset)`` [gain 2, offset 0.3]; ``underexpose``
  ``gain x`` [gain 0.3]; ``gain``: high sensor gain, ``clip(gain x + N(0, noise_std²))``
  [gain 2, std 0.08].
- Sensor: ``salt_pepper``: a ``fraction`` [0.1] of pixels set to 0 or 255 at random;
  ``stripes``: a ``fraction`` [0.25] of rows dead (0), as a failing read-out line.
- Wrong but clean frames: ``stale``: frame ``k - lag`` [lag 1] shown again (a frozen or
  late buffer); ``swap``: a frame from another episode (the ``donor`` frames given to
  :meth:`Corruption.plan`), or without donors the frame ``lag`` [8] steps earlier. Both need
  the earlier frames, which the plan keeps as :meth:`CorruptionPlan.apply` sees them (closed
  loop); an early frame with no such history is shown unchanged. A stale frame of a slowly
  moving scene is the true frame up to the motion in ``lag`` steps: undetectable in principle
  once that motion is below the model's measurement noise.

Schedule (section IV-B): ``N_o`` occurrences, each ``D`` consecutive frames, placed uniformly at
random without overlap in frames ``[first, T)``; one occurrence keeps one rectangle for its ``D``
frames (an object in front of the camera). ``N_o = None`` corrupts every frame from ``first``
on, each with its own rectangle. Everything is a function of the seed; the clean frame is never
modified (a corrupted copy is returned).

Scene kinds (:data:`SCENE_KINDS`: ``occluder``, ``lighting``, ``camera_shake``, ``distractors``,
``texture``, ``motion_blur``, ``sensor_noise``; :mod:`lgssm_ppl.tasks.scene.kinds`) are rendered
by MuJoCo in the task's own scene, with the same schedule: one occurrence is one event (one
pass of an occluder, one light, one texture), ``N_o = None`` gives every frame from ``first`` on
its own. Their parameters are the ``scene`` field (``--corrupt kind=occluder,N_o=2,D=4,
size_max=1``). They need the simulator at render time: :meth:`Corruption.plan` with ``task=``
(``lgssm collect``, ``lgssm control`` and ``lgssm evaluate --scene-corrupt`` render them), never
a finished frame, and never training or calibration data (:func:`refuse_scene_data`).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

__all__ = ["Corruption", "CorruptionPlan", "KINDS", "IMAGE_KINDS", "SCENE_KINDS",
           "refuse_scene_data"]

IMAGE_KINDS = ("noise", "abs_noise", "obstruction", "drop", "occlusion_black", "occlusion_grey",
         "blur", "defocus", "overexpose", "underexpose", "gain", "salt_pepper", "stripes",
         "stale", "swap")
SCENE_KINDS = ("occluder", "lighting", "camera_shake", "distractors", "texture", "motion_blur",
               "sensor_noise")
"""Kinds rendered in the task's scene (:mod:`lgssm_ppl.tasks.scene.kinds`, which keeps the same
list; a third-party one registers under ``lgssm_ppl.scene_perturbations``)."""
KINDS = IMAGE_KINDS + SCENE_KINDS
# Per-kind noise defaults: plain zero-mean noise, the released code's |N(0.25, 0.25)|, gain's.
_NOISE_DEFAULTS = {"noise": (0.0, 0.25), "abs_noise": (0.25, 0.25), "gain": (0.0, 0.08)}
_RECTANGLES = ("obstruction", "occlusion_black", "occlusion_grey")
_FILL = {"obstruction": 255, "occlusion_black": 0, "occlusion_grey": 128}
# (gain, offset, radius at 32 px, fraction, lag) defaults per kind
_DEFAULTS = {"overexpose": {"gain": 2.0, "offset": 0.3}, "underexpose": {"gain": 0.3, "offset": 0.0},
             "gain": {"gain": 2.0, "offset": 0.0}, "blur": {"radius": 1.5}, "defocus": {"radius": 2.5},
             "salt_pepper": {"fraction": 0.1}, "stripes": {"fraction": 0.25},
             "stale": {"lag": 1}, "swap": {"lag": 8}}


@dataclass(frozen=True)
class Corruption:
    """What to corrupt and how often; serialisable (:meth:`to_dict`, :meth:`parse`, ``str``).

    Attributes:
        kind: one of :data:`KINDS`.
        N_o: number of occurrences, or ``None`` for every frame.
        D: frames per occurrence.
        first: earliest frame an occurrence may cover.
        noise_mean, noise_std: parameters of ``ε`` for the noise kinds (``None``: kind default).
        min_side, max_side, max_offset: obstruction geometry in pixels.
        gain, offset: exposure kinds' ``gain x + offset``; radius: blur std / defocus disk radius
            in pixels at 32 px (scaled with the image); fraction: pixels (salt_pepper) or rows
            (stripes) hit; lag: frames back for ``stale`` / ``swap`` (``None``: kind default).
        scene: a scene kind's parameters as sorted ``(name, value)`` pairs, defaults filled in
            (:mod:`lgssm_ppl.tasks.scene.kinds`); empty for the image kinds.
    """

    kind: str = "obstruction"
    N_o: int | None = None
    D: int = 1
    first: int = 0
    noise_mean: float | None = None
    noise_std: float | None = None
    min_side: int = 12
    max_side: int = 47
    max_offset: int = 23
    gain: float | None = None
    offset: float | None = None
    radius: float | None = None
    fraction: float | None = None
    lag: int | None = None
    scene: tuple = ()

    def __post_init__(self):
        if self.kind not in KINDS and not _is_scene_kind(self.kind):
            raise ValueError(f"unknown corruption kind {self.kind!r}; known kinds: "
                             f"{', '.join(_known_kinds())}")
        given = dict(self.scene.items() if isinstance(self.scene, dict) else self.scene)
        if self.is_scene:
            object.__setattr__(self, "scene", _perturbation(self.kind).check(given))
        elif given:
            raise ValueError(f"corruption kind {self.kind!r} is applied to the finished frame and "
                             f"takes no scene parameters (got {', '.join(sorted(given))}); scene "
                             f"kinds: {', '.join(SCENE_KINDS)}")
        for key, value in _DEFAULTS.get(self.kind, {}).items():
            if getattr(self, key) is None:
                object.__setattr__(self, key, value)
        if self.gain is not None and not self.gain >= 0:
            raise ValueError(f"gain must be >= 0, got {self.gain}")
        if self.radius is not None and not self.radius > 0:
            raise ValueError(f"radius must be > 0 px, got {self.radius}")
        if self.fraction is not None and not 0 < self.fraction <= 1:
            raise ValueError(f"fraction must be in (0, 1], got {self.fraction}")
        if self.lag is not None and self.lag < 1:
            raise ValueError(f"lag must be >= 1 frame, got {self.lag}")
        mean, std = _NOISE_DEFAULTS.get(self.kind, (None, None))
        if self.noise_mean is None:
            object.__setattr__(self, "noise_mean", mean)
        if self.noise_std is None:
            object.__setattr__(self, "noise_std", std)
        for key in ("noise_mean", "noise_std", "gain", "offset", "radius", "fraction"):
            value = getattr(self, key)
            if value is not None and not math.isfinite(value):
                raise ValueError(f"{key} must be finite, got {value}")
        if self.kind in _NOISE_DEFAULTS and not self.noise_std > 0:
            raise ValueError(f"noise_std must be > 0, got {self.noise_std}")
        if self.N_o is not None and self.N_o < 0:
            raise ValueError(f"N_o must be >= 0 or None (every frame), got {self.N_o}")
        if self.D < 1 or self.first < 0:
            raise ValueError(f"need D >= 1 and first >= 0, got D={self.D}, first={self.first}")
        if not 1 <= self.min_side <= self.max_side or self.max_offset < 0:
            raise ValueError(
                f"need 1 <= min_side <= max_side and max_offset >= 0, got min_side={self.min_side}, "
                f"max_side={self.max_side}, max_offset={self.max_offset}"
            )

    @property
    def is_scene(self) -> bool:
        """Whether the kind is rendered in the task's scene (needs the simulator)."""
        return _is_scene_kind(self.kind)

    @classmethod
    def parse(cls, spec: str) -> "Corruption":
        """From a CLI string ``"kind=obstruction,N_o=2,D=2"`` or ``"kind=occluder,size_max=1"``
        (a scene kind's parameters are further keys); unknown keys and bad values raise."""
        fields = {f.name: f for f in dataclasses.fields(cls) if f.name != "scene"}
        items = [item for item in (s.strip() for s in spec.split(",")) if item]
        kinds = [i.partition("=")[2].strip() for i in items if i.partition("=")[0].strip() == "kind"]
        scene_kind = bool(kinds) and _is_scene_kind(kinds[-1])
        values: dict[str, object] = {}
        scene: dict[str, str] = {}
        for item in items:
            key, sep, text = item.partition("=")
            key, text = key.strip(), text.strip()
            if sep and key not in fields and scene_kind:
                scene[key] = text  # checked against the kind's parameters
                continue
            if not sep or key not in fields:
                extra = (f"; scene kinds ({', '.join(SCENE_KINDS)}) take their own parameters "
                         "after kind=NAME") if not scene_kind else ""
                raise ValueError(
                    f"bad corruption setting {item!r} in {spec!r}: expected KEY=VALUE with KEY one "
                    f"of {', '.join(fields)}{extra}"
                )
            values[key] = _parse_value(key, text, spec)
        return cls(**values, scene=tuple(scene.items()))

    @classmethod
    def from_dict(cls, d: dict) -> "Corruption":
        """Inverse of :meth:`to_dict` (e.g. from an episode's metadata)."""
        unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"unknown corruption setting(s) {sorted(unknown)} in {d}")
        d = dict(d)
        d["scene"] = tuple((d.get("scene") or {}).items())
        return cls(**d)

    def to_dict(self) -> dict:
        """The fields as JSON values; ``scene`` (a dict) only for a scene kind, so an image
        corruption's record is what it was before scene kinds existed."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        out.pop("scene")
        if self.scene:
            out["scene"] = dict(self.scene)
        return out

    def __str__(self) -> str:
        items = {k: v for k, v in self.to_dict().items() if k != "scene"}
        items.update(self.scene)
        return ",".join(f"{k}={'none' if v is None else v}" for k, v in items.items())

    def plan(self, n_frames: int, image_shape: tuple[int, int], rng: np.random.Generator,
             donor: np.ndarray | None = None, task=None):
        """Draw the schedule and the obstruction rectangles for an episode of ``n_frames``.

        Args:
            n_frames: ``T``.
            image_shape: ``(H, W)``.
            rng: the only source of randomness (the plan also draws a seed for the noise).
            donor: uint8 ``(N, H, W)`` frames of other episodes for ``swap`` (one drawn per frame).
            task: the task whose scene a scene kind renders in (required for those; made
                before the task is reset: its model may be rebuilt with the kind's additions).

        Returns:
            a :class:`CorruptionPlan` (a :class:`~lgssm_ppl.tasks.scene.plan.ScenePlan` for a
            scene kind), applied frame by frame as frames arrive (closed loop).
        """
        H, W = image_shape
        if self.is_scene:
            return self._scene_plan(n_frames, rng, task)
        starts, duration = self._starts(n_frames, rng, self.first)
        labels = [{"kind": "none", "occurrence": -1, "rect": None} for _ in range(n_frames)]
        for i, s in enumerate(starts):
            rect = self._rectangle(H, W, rng) if self.kind in _RECTANGLES else None
            for k in range(s, min(s + duration, n_frames)):
                labels[k] = {"kind": self.kind, "occurrence": i, "rect": rect}
        if donor is not None:
            donor = _check_frames(donor, ndim=3)
            if self.kind == "swap":
                for k, lab in enumerate(labels):
                    if lab["kind"] == "swap":
                        lab["donor"] = int(rng.integers(donor.shape[0]))
        return CorruptionPlan(self, labels, int(rng.integers(2**63)), donor)

    def _starts(self, n_frames: int, rng: np.random.Generator, first: int) -> tuple[list, int]:
        """The occurrences' first frames and their duration."""
        span = n_frames - first
        if self.N_o is None:
            return list(range(first, n_frames)), 1
        free = span - self.N_o * self.D
        if free < 0:
            raise ValueError(
                f"{self.N_o} occurrences of {self.D} frames do not fit in frames "
                f"[{first}, {n_frames}); lower N_o or D, or use longer episodes"
            )
        # Uniform non-overlapping placement: choose which of the free + N_o slots are
        # occurrences (stars and bars), then stretch each chosen slot to D frames.
        chosen = np.sort(rng.choice(free + self.N_o, size=self.N_o, replace=False))
        return [first + int(c) - i + i * self.D for i, c in enumerate(chosen)], self.D

    def _scene_plan(self, n_frames: int, rng: np.random.Generator, task):
        if task is None:
            raise ValueError(
                f"corruption kind {self.kind!r} is rendered in the task's scene by the simulator, "
                "not painted on a finished frame: use it where frames are rendered (lgssm "
                "collect --corrupt, lgssm control --corrupt, lgssm evaluate --scene-corrupt)")
        from lgssm_ppl.tasks.scene.plan import ScenePlan

        kind = _perturbation(self.kind)
        starts, duration = self._starts(n_frames, rng, max(self.first, kind.first_frame))
        return ScenePlan(self, kind, dict(self.scene), [(s, duration) for s in starts], n_frames,
                         int(rng.integers(2**63)), task)

    def _rectangle(self, H: int, W: int, rng: np.random.Generator) -> list[int]:
        """``[top, left, height, width]`` clipped to the image."""
        top, left = (int(v) for v in rng.integers(0, self.max_offset + 1, size=2))
        h, w = (int(v) for v in rng.integers(self.min_side, self.max_side + 1, size=2))
        return [top, left, max(0, min(h, H - top)), max(0, min(w, W - left))]

    def apply(self, images: np.ndarray, rng: np.random.Generator,
              donor: np.ndarray | None = None) -> tuple[np.ndarray, list[dict]]:
        """Corrupt a whole episode at once.

        Args:
            images: uint8 ``(T, H, W)``; not modified.
            rng: source of the schedule and noise.
            donor: other episodes' frames for ``swap`` (see :meth:`plan`).

        Returns:
            corrupted uint8 ``(T, H, W)`` and per-frame labels (see :class:`CorruptionPlan`).
        """
        images = _check_frames(images, ndim=3)
        if self.is_scene:
            self._scene_plan(images.shape[0], rng, None)
        plan = self.plan(images.shape[0], images.shape[1:], rng, donor)
        return np.stack([plan.apply(k, x) for k, x in enumerate(images)]), plan.labels


@dataclass(frozen=True)
class CorruptionPlan:
    """One episode's drawn corruption schedule.

    Attributes:
        corruption: the spec it was drawn from.
        labels: per frame ``{"kind": "none" | kind, "occurrence": i or -1,
            "rect": [top, left, h, w] or None}``.
        noise_seed: seed of frame ``k``'s noise (``default_rng((noise_seed, k))``), so a frame's
            noise does not depend on which frames were corrupted before it.
        donor: frames a ``swap`` draws from (label ``"donor"``: which), or None.
        history: the clean frames :meth:`apply` has seen, by index (for ``stale`` / ``swap``).
    """

    corruption: Corruption
    labels: list
    noise_seed: int
    donor: np.ndarray | None = None
    history: dict = dataclasses.field(default_factory=dict, repr=False, compare=False)

    @property
    def corrupted(self) -> np.ndarray:
        """bool ``(T,)``: which frames the plan corrupts."""
        return np.array([lab["kind"] != "none" for lab in self.labels])

    def before_step(self) -> None:
        """Called before each step of the task; an image corruption keeps nothing of it."""

    def close(self) -> None:
        """Nothing to release (a scene plan releases its renderer)."""

    def apply(self, k: int, image: np.ndarray) -> np.ndarray:
        """Frame ``k`` as the model sees it: a corrupted copy of uint8 ``(H, W)`` ``image``."""
        image = _check_frames(image, ndim=2)
        if not 0 <= k < len(self.labels):
            raise ValueError(f"frame {k} is outside this plan's {len(self.labels)} frames")
        label = self.labels[k]
        kind = label["kind"]
        c = self.corruption
        if c.kind in ("stale", "swap"):
            self.history[k] = image.copy()
        if kind == "none":
            return image.copy()
        if kind == "drop":
            return np.zeros_like(image)
        if kind in _RECTANGLES:
            top, left, h, w = label["rect"]
            out = image.copy()
            out[top:top + h, left:left + w] = _FILL[kind]
            return out
        if kind == "swap" and "donor" in label:
            return self.donor[label["donor"]].copy()
        if kind in ("stale", "swap"):
            old = self.history.get(k - c.lag)
            return image.copy() if old is None else old.copy()
        rng = np.random.default_rng((self.noise_seed, k))
        x = image.astype(np.float64) / 255.0
        if kind in ("noise", "abs_noise", "gain"):
            eps = rng.normal(c.noise_mean, c.noise_std, image.shape)
            if kind == "abs_noise":
                eps = np.abs(eps)
            x = (c.gain * x if kind == "gain" else x) + eps
        elif kind in ("overexpose", "underexpose"):
            x = c.gain * x + c.offset
        elif kind in ("blur", "defocus"):
            from scipy import ndimage

            r = c.radius * image.shape[-1] / 32.0
            if kind == "blur":
                x = ndimage.gaussian_filter(x, r, mode="nearest")
            else:
                n = int(np.ceil(r))
                yy, xx = np.mgrid[-n:n + 1, -n:n + 1]
                disk = (yy ** 2 + xx ** 2 <= r ** 2).astype(np.float64)
                x = ndimage.convolve(x, disk / disk.sum(), mode="nearest")
        elif kind == "salt_pepper":
            hit = rng.random(image.shape) < c.fraction
            x = np.where(hit, (rng.random(image.shape) < 0.5).astype(np.float64), x)
        elif kind == "stripes":
            rows = rng.random(image.shape[0]) < c.fraction
            if not rows.any():
                rows[rng.integers(image.shape[0])] = True
            x = x.copy()
            x[rows] = 0.0
        return np.rint(np.clip(x, 0.0, 1.0) * 255.0).astype(np.uint8)


def _is_scene_kind(kind) -> bool:
    if kind in SCENE_KINDS:
        return True
    if kind in IMAGE_KINDS or not isinstance(kind, str):
        return False
    from lgssm_ppl.tasks.scene.kinds import SCENE_PERTURBATIONS

    return kind in SCENE_PERTURBATIONS


def _known_kinds() -> tuple:
    from lgssm_ppl.tasks.scene.kinds import SCENE_PERTURBATIONS

    return IMAGE_KINDS + tuple(dict.fromkeys(SCENE_KINDS + tuple(SCENE_PERTURBATIONS.names())))


def _perturbation(kind: str):
    from lgssm_ppl.tasks.scene.kinds import SCENE_PERTURBATIONS

    return SCENE_PERTURBATIONS.create(kind)


def refuse_scene_data(corruption: dict | None, path, what: str) -> None:
    """A ``ValueError`` when an episode's recorded ``corruption`` (its metadata's) is a scene
    kind: such episodes are for evaluation and never enter ``what`` ("training",
    "calibration")."""
    kind = (corruption or {}).get("kind")
    if kind is not None and _is_scene_kind(kind):
        raise ValueError(f"{path} was collected with the scene perturbation kind={kind}, which is "
                         f"for evaluation only and never used in {what}; {what} reads episodes "
                         "collected without --corrupt (or with an image corruption)")


def _check_frames(images: np.ndarray, ndim: int) -> np.ndarray:
    images = np.asarray(images)
    if images.dtype != np.uint8 or images.ndim != ndim:
        want = "(T, H, W)" if ndim == 3 else "(H, W)"
        raise ValueError(
            f"corruptions act on uint8 mono8 frames {want}, got {images.dtype} {images.shape}; "
            f"convert float images with np.rint(x * 255).astype(np.uint8)"
        )
    return images


def _parse_value(key: str, text: str, spec: str):
    if text.lower() == "none" and key in ("N_o", "noise_mean", "noise_std", "gain", "offset",
                                          "radius", "fraction", "lag"):
        return None
    try:
        if key == "kind":
            return text
        if key in ("noise_mean", "noise_std", "gain", "offset", "radius", "fraction"):
            value = float(text)
            if not math.isfinite(value):
                raise ValueError(f"corruption setting {key}={text!r} in {spec!r} is not finite; "
                                 "give a finite number")
            return value
        return int(text)
    except ValueError as err:
        if "not finite" in str(err):
            raise
        raise ValueError(f"corruption setting {key}={text!r} in {spec!r} is not a number") from None
