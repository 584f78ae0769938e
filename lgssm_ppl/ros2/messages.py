"""What the importer takes from one ROS 2 message.

- **Frames** (:func:`frame`): ``sensor_msgs/msg/Image`` in ``mono8``, ``mono16``, ``rgb8``,
  ``bgr8``, ``rgba8``, ``bgra8`` or ``16UC1``, and ``sensor_msgs/msg/CompressedImage`` (JPEG or
  PNG, decoded by Pillow, which matplotlib already requires). A frame is cropped to the
  rectangle ``(x, y, w, h)`` (default: the centred square), grayed with the ITU-R 601
  weights (0.299 R + 0.587 G + 0.114 B) and resized to ``size x size`` by averaging the
  source pixels each output pixel covers. It stays float32 in the source's units (0..255, or raw 16-bit
  values) until :func:`to_uint8` scales the whole recording to uint8.
- **Actions** (:func:`action`): the ``data`` of ``std_msgs/msg/Float64MultiArray`` (or
  ``Float32MultiArray``), or the ``velocity``, ``position`` or ``effort`` field of a
  ``sensor_msgs/msg/JointState``, or of the first point of a
  ``trajectory_msgs/msg/JointTrajectory`` (``velocities``, ``positions``, ``effort``);
  ``joints`` picks and orders joints by name.
- **States** (:func:`state`): a ``sensor_msgs/msg/JointState``'s positions (named by their
  joints), then its velocities where it has them (``JOINT_velocity``).
"""
from __future__ import annotations

import io
import re
from typing import Any, Sequence

import numpy as np

__all__ = ["IMAGE_TYPES", "ACTION_TYPES", "STATE_TYPES", "ENCODINGS", "ACTION_FIELDS",
           "frame", "to_uint8", "action", "action_names", "state", "state_coordinates"]

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
ACTION_TYPES = ("std_msgs/msg/Float64MultiArray", "std_msgs/msg/Float32MultiArray",
                "sensor_msgs/msg/JointState", "trajectory_msgs/msg/JointTrajectory")
STATE_TYPES = ("sensor_msgs/msg/JointState",)
# encoding -> (channels, dtype)
ENCODINGS = {"mono8": (1, np.uint8), "mono16": (1, np.uint16), "16UC1": (1, np.uint16),
             "rgb8": (3, np.uint8), "bgr8": (3, np.uint8), "rgba8": (4, np.uint8),
             "bgra8": (4, np.uint8)}
_SIXTEEN = ("mono16", "16UC1")
ACTION_FIELDS = ("auto", "data", "velocity", "position", "effort")
_GRAY = np.array([0.299, 0.587, 0.114], np.float32)


def _square(h: int, w: int) -> tuple[int, int, int, int]:
    side = min(h, w)
    return (w - side) // 2, (h - side) // 2, side, side


def _raw_image(msg) -> tuple[np.ndarray, bool]:
    """``sensor_msgs/msg/Image`` as ``(H, W, C)`` in its own dtype; and whether it is 16-bit."""
    enc = msg.encoding
    if enc not in ENCODINGS:
        raise ValueError(f"image encoding {enc!r} is not supported; supported: "
                         f"{', '.join(ENCODINGS)} (or sensor_msgs/msg/CompressedImage)")
    channels, dtype = ENCODINGS[enc]
    itemsize = np.dtype(dtype).itemsize
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, np.uint8)
    if step < w * channels * itemsize or data.size < h * step:
        raise ValueError(f"a {enc} image of {h}x{w} declares step {step} and holds {data.size} "
                         f"bytes, expected step >= {w * channels * itemsize} and {h * step} bytes")
    rows = data[:h * step].reshape(h, step)[:, :w * channels * itemsize]
    order = ">" if msg.is_bigendian else "<"
    pixels = np.ascontiguousarray(rows).view(np.dtype(dtype).newbyteorder(order) if itemsize > 1 else dtype)
    pixels = pixels.reshape(h, w, channels)
    if enc.startswith("bgr"):
        pixels = pixels[..., [2, 1, 0] + ([3] if channels == 4 else [])]
    return pixels, enc in _SIXTEEN


def _compressed(msg) -> tuple[np.ndarray, bool]:
    """``sensor_msgs/msg/CompressedImage`` decoded by Pillow as ``(H, W, C)``."""
    from PIL import Image, UnidentifiedImageError

    fmt = str(msg.format)
    if "compressedDepth" in fmt:
        raise ValueError(f"CompressedImage format {fmt!r} (compressedDepth) is not supported; "
                         "supported: jpeg and png (record the raw 16UC1 image instead)")
    try:
        image = Image.open(io.BytesIO(np.asarray(msg.data, np.uint8).tobytes()))
        image.load()
    except (UnidentifiedImageError, OSError, ValueError) as err:
        raise ValueError(f"a CompressedImage of format {fmt!r} cannot be decoded ({err}); "
                         "supported: jpeg and png") from None
    if image.mode in ("I;16", "I;16B", "I"):
        return np.asarray(image, np.float32)[..., None], True
    if image.mode not in ("L", "RGB"):
        image = image.convert("RGB")
    pixels = np.asarray(image)
    return (pixels[..., None] if pixels.ndim == 2 else pixels), False


def frame(msg, msgtype: str, size: int, crop: Sequence[int] | None) -> tuple[np.ndarray, bool]:
    """One image message as float32 ``(size, size)`` gray in its source units, and whether
    those units are 16-bit."""
    from PIL import Image

    pixels, sixteen = (_compressed(msg) if msgtype.endswith("CompressedImage") else _raw_image(msg))
    h, w = pixels.shape[:2]
    x, y, cw, ch = crop if crop is not None else _square(h, w)
    if x < 0 or y < 0 or cw < 1 or ch < 1 or x + cw > w or y + ch > h:
        raise ValueError(f"--crop {x},{y},{cw},{ch} does not lie inside the {w}x{h} image "
                         "(X,Y,W,H in pixels, X+W <= width, Y+H <= height)")
    pixels = pixels[y:y + ch, x:x + cw]
    if pixels.shape[-1] >= 3:
        rgb = np.ascontiguousarray(pixels[..., :3]).reshape(-1, 3).astype(np.float32)
        gray = (rgb @ _GRAY).reshape(ch, cw)
    else:
        gray = np.ascontiguousarray(pixels[..., 0], np.float32)
    resized = Image.fromarray(gray, mode="F").resize((size, size), Image.BOX)
    return np.asarray(resized, np.float32), sixteen


def to_uint8(frames: np.ndarray, sixteen: bool, depth_max: float | None) -> tuple[np.ndarray, float]:
    """Frames in source units as uint8 and the value that maps to 255: 255 for 8-bit
    sources; for 16-bit ones ``depth_max`` or the largest value of the recording's
    resized frames (an average over each output pixel's source pixels, so one hot pixel does
    not set the scale)."""
    top = 255.0
    if sixteen:
        top = float(depth_max) if depth_max is not None else float(frames.max(initial=0.0))
        top = top if top > 0 else 1.0
    return np.clip(np.rint(frames * (255.0 / top)), 0, 255).astype(np.uint8), top


def _field(msgtype: str, field: str) -> str:
    if field == "auto":
        return "data" if "MultiArray" in msgtype else "velocity"
    if ("MultiArray" in msgtype) != (field == "data"):
        what = "data" if "MultiArray" in msgtype else "velocity, position or effort"
        raise ValueError(f"--action-field {field} does not fit {msgtype}; it has {what}")
    return field


def _pick(values: np.ndarray, names: Sequence[str], joints: Sequence[str], what: str) -> np.ndarray:
    if not joints:
        return values
    index = {n: i for i, n in enumerate(names)}
    missing = [j for j in joints if j not in index]
    if missing:
        raise ValueError(f"{what} has no joint {', '.join(map(repr, missing))}; its joints: "
                         f"{', '.join(names) or 'none'}")
    return values[[index[j] for j in joints]]


_TRAJECTORY_FIELD = {"velocity": "velocities", "position": "positions", "effort": "effort"}


def action(msg, msgtype: str, field: str, joints: Sequence[str]) -> np.ndarray:
    """The action vector a command message carries (see the module docstring)."""
    field = _field(msgtype, field)
    if field == "data":
        values = np.asarray(msg.data, np.float64)
        if joints:
            raise ValueError(f"--action-joints picks joints of a JointState or JointTrajectory, "
                             f"not of a {msgtype}")
        return values
    if msgtype.endswith("JointTrajectory"):
        if not msg.points:
            return np.zeros(0)
        values = np.asarray(getattr(msg.points[0], _TRAJECTORY_FIELD[field]), np.float64)
        return _pick(values, list(msg.joint_names), joints, f"a {msgtype}")
    values = np.asarray(getattr(msg, field), np.float64)
    return _pick(values, list(msg.name), joints, f"a {msgtype}")


def action_names(msg, msgtype: str, field: str, joints: Sequence[str], dim: int) -> list[str]:
    """Names of the action's entries: ``JOINT.FIELD`` where the message names joints."""
    field = _field(msgtype, field)
    if field == "data":
        return [f"data[{i}]" for i in range(dim)]
    names = list(joints) or list(msg.joint_names if msgtype.endswith("JointTrajectory") else msg.name)
    return [f"{n}.{field}" for n in names][:dim]


def state(msg: Any, joints: Sequence[str]) -> np.ndarray:
    """A JointState's positions, then its velocities where it has them (picked by ``joints``)."""
    names = list(msg.name)
    position = _pick(np.asarray(msg.position, np.float64), names, joints, "the state's JointState")
    velocity = np.asarray(msg.velocity, np.float64)
    if velocity.size:
        velocity = _pick(velocity, names, joints, "the state's JointState")
    return np.concatenate([position, velocity])


def _identifier(name: str) -> str:
    """A joint name as a state coordinate's name: characters outside ``[A-Za-z0-9_]`` become
    ``_``, and a leading digit gets a ``j`` before it."""
    out = re.sub(r"\W", "_", name, flags=re.ASCII) or "joint"
    return f"j{out}" if out[0].isdigit() else out


def state_coordinates(msg: Any, joints: Sequence[str], unit: str) -> list[dict]:
    """The state's coordinates (``lgssm_ppl.tasks.base.Coordinate.to_dict()`` each): one per
    joint position, named by its joint, in ``unit``; then one per velocity
    (``JOINT_velocity``, ``unit/s``, not a position)."""
    names = [_identifier(n) for n in (list(joints) or list(msg.name))]
    out = [{"name": n, "unit": unit, "periodic": False, "position": True} for n in names]
    if np.asarray(msg.velocity).size:
        out += [{"name": f"{n}_velocity", "unit": f"{unit}/s", "periodic": False, "position": False}
                for n in names]
    return out
