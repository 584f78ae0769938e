"""``lgssm export-ros2``: episode logs as one ROS 2 bag, written with ``rosbags``.

The bag is a directory (``metadata.yaml`` and one MCAP file, what ``ros2 bag record`` writes
and ``ros2 bag info`` reads) with CDR messages of the standard types (ROS 2 Humble
definitions, stored in the bag):

- ``/camera/image``: ``sensor_msgs/msg/Image``, ``mono8``: what the model saw;
  ``/camera/image_clean`` the frame before corruption where one was applied.
- ``/state``: ``sensor_msgs/msg/JointState``: ``name`` the episode's state names,
  ``position`` the values (where the episode has a state).
- ``/action``: ``std_msgs/msg/Float64MultiArray`` (one dimension ``action``), logged halfway
  between the frames it moves between, as in the episode logs.
- ``/alpha``: ``std_msgs/msg/Float64``, the measurement weight the controller used;
  ``/mpc/plan``: ``std_msgs/msg/Float64MultiArray`` of the planned controls (dimensions
  ``horizon`` and ``control``); ``/latent``: the filtered mean; ``/reward``:
  ``std_msgs/msg/Float64`` (each where the episode logged it).
- ``/episode``: ``std_msgs/msg/String`` at each episode's first frame: its file name and
  metadata as JSON; ``/camera/corruption``: ``std_msgs/msg/String``, each frame's corruption
  label as JSON (where one was applied).

Episodes follow one another in time: episode ``e`` starts :data:`EPISODE_GAP_S` (or ten
control periods, the longer) after the last frame of episode ``e - 1``, so that ``lgssm
import`` splits the bag back into its episodes; the first starts at time 0. The bag is written under a temporary name beside
``out`` and renamed into place when complete; an existing ``out`` is refused.
"""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from lgssm_ppl.mcap_log import (ACTION_TOPIC, ALPHA_TOPIC, CLEAN_IMAGE_TOPIC, CORRUPTION_TOPIC,
                                IMAGE_TOPIC, LATENT_TOPIC, PLAN_TOPIC, REWARD_TOPIC, STATE_TOPIC,
                                episode_logs, jsonable, read_episode)
from lgssm_ppl.ros2.bag import require_ros2

__all__ = ["export_ros2"]

EPISODE_TOPIC = "/episode"
EPISODE_GAP_S = 1.0
_TYPES = {IMAGE_TOPIC: "sensor_msgs/msg/Image", CLEAN_IMAGE_TOPIC: "sensor_msgs/msg/Image",
          STATE_TOPIC: "sensor_msgs/msg/JointState", ACTION_TOPIC: "std_msgs/msg/Float64MultiArray",
          ALPHA_TOPIC: "std_msgs/msg/Float64", PLAN_TOPIC: "std_msgs/msg/Float64MultiArray",
          LATENT_TOPIC: "std_msgs/msg/Float64MultiArray", REWARD_TOPIC: "std_msgs/msg/Float64",
          EPISODE_TOPIC: "std_msgs/msg/String", CORRUPTION_TOPIC: "std_msgs/msg/String"}


class _Messages:
    """Builds the messages of :data:`_TYPES` from a typestore."""

    def __init__(self, typestore):
        self.ts = typestore
        self.T = typestore.types

    def header(self, ns: int, frame_id: str = "camera"):
        return self.T["std_msgs/msg/Header"](self.T["builtin_interfaces/msg/Time"](ns // 10**9, ns % 10**9),
                                             frame_id)

    def image(self, ns: int, frame: np.ndarray):
        h, w = frame.shape
        return self.T["sensor_msgs/msg/Image"](self.header(ns), h, w, "mono8", 0, w,
                                               np.ascontiguousarray(frame, np.uint8).reshape(-1))

    def joint_state(self, ns: int, names: list[str], values: np.ndarray):
        return self.T["sensor_msgs/msg/JointState"](self.header(ns, "state"), list(names),
                                                    np.asarray(values, np.float64), np.zeros(0), np.zeros(0))

    def array(self, values, labels: Sequence[str]):
        values = np.asarray(values, np.float64)
        shape = values.shape if values.ndim else (1,)
        strides = [int(np.prod(shape[i:])) for i in range(len(shape))]
        dims = [self.T["std_msgs/msg/MultiArrayDimension"](label, int(n), s)
                for label, n, s in zip(labels, shape, strides)]
        return self.T["std_msgs/msg/Float64MultiArray"](self.T["std_msgs/msg/MultiArrayLayout"](dims, 0),
                                                        values.reshape(-1))

    def float64(self, value: float):
        return self.T["std_msgs/msg/Float64"](float(value))

    def string(self, text: str):
        return self.T["std_msgs/msg/String"](text)


def _episode_messages(ep, m: _Messages, offset_ns: int) -> Iterable[tuple[str, int, object]]:
    """``(topic, time ns, message)`` of one episode, ``offset_ns`` added to its times."""
    def ns(t: float) -> int:
        return offset_ns + int(round(t * 1e9))

    times = ep.times
    names = list(ep.metadata.get("state_names") or [])
    meta = json.dumps({"file": os.path.basename(ep.path), **jsonable(ep.metadata, True)})
    yield EPISODE_TOPIC, ns(times[0]) if len(times) else offset_ns, m.string(meta)
    for k, t in enumerate(times):
        yield IMAGE_TOPIC, ns(t), m.image(ns(t), ep.images[k])
        if ep.clean_images is not None:
            yield CLEAN_IMAGE_TOPIC, ns(t), m.image(ns(t), ep.clean_images[k])
        if ep.states.shape[1]:
            yield STATE_TOPIC, ns(t), m.joint_state(ns(t), names or [f"s{i}" for i in range(ep.states.shape[1])],
                                                    ep.states[k])
    period = float(ep.metadata.get("control_period", 0.0) or 0.0)
    for k, u in enumerate(ep.actions):
        t = times[k] + 0.5 * period
        yield ACTION_TOPIC, ns(t), m.array(u, ["action"])
    for t, p in ep.topics.get(ALPHA_TOPIC, []):
        if isinstance(p, dict) and isinstance(p.get("alpha"), (int, float)):
            yield ALPHA_TOPIC, ns(t), m.float64(p["alpha"])
    for t, p in ep.topics.get(PLAN_TOPIC, []):
        if isinstance(p, dict) and isinstance(p.get("u"), list):
            yield PLAN_TOPIC, ns(t), m.array(np.asarray(p["u"], np.float64), ["horizon", "control"])
    for t, p in ep.topics.get(LATENT_TOPIC, []):
        if isinstance(p, dict) and isinstance(p.get("mean"), list):
            yield LATENT_TOPIC, ns(t), m.array(p["mean"], ["latent"])
    for t, p in ep.topics.get(CORRUPTION_TOPIC, []):
        yield CORRUPTION_TOPIC, ns(t), m.string(json.dumps(jsonable(p, True)))
    for t, p in ep.topics.get(REWARD_TOPIC, []):
        if isinstance(p, dict) and isinstance(p.get("reward"), (int, float)):
            yield REWARD_TOPIC, ns(t), m.float64(p["reward"])


def export_ros2(sources: Sequence[str | os.PathLike], out: str | os.PathLike) -> dict:
    """Write the episode logs of ``sources`` (files or folders) as the bag ``out``; returns
    ``{"bag", "episodes", "messages": {topic: count}, "duration_s"}``."""
    require_ros2("lgssm export-ros2")
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    out = Path(out)
    if out.exists():
        raise FileExistsError(f"--out {out} already exists; a bag is written to a new path "
                              "(remove it or choose another)")
    files = episode_logs(sources)
    staging = out.parent / f".{out.name}.part-{os.getpid()}"
    if staging.exists():
        shutil.rmtree(staging)
    staging.mkdir(parents=True)
    typestore = get_typestore(Stores.ROS2_HUMBLE)
    m = _Messages(typestore)
    counts: dict[str, int] = {}
    offset = 0
    try:
        with Writer(staging / out.name, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
            writer.set_custom_data("lgssm_ppl.episodes", json.dumps([f.name for f in files]))
            connections = {}
            for f in files:
                ep = read_episode(f)
                period_ns = int(round(float(ep.metadata.get("control_period", 0.0) or 0.0) * 1e9))
                for topic, ns, msg in sorted(_episode_messages(ep, m, offset), key=lambda x: x[1]):
                    if topic not in connections:
                        connections[topic] = writer.add_connection(topic, _TYPES[topic], typestore=typestore)
                    writer.write(connections[topic], ns, typestore.serialize_cdr(msg, _TYPES[topic]))
                    counts[topic] = counts.get(topic, 0) + 1
                end = offset + (int(round(ep.times[-1] * 1e9)) if len(ep.times) else 0)
                offset = end + max(int(EPISODE_GAP_S * 1e9), 10 * period_ns)
        os.rename(staging / out.name, out)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return {"bag": str(out), "episodes": len(files), "messages": dict(sorted(counts.items())),
            "duration_s": end * 1e-9 if files else 0.0}
