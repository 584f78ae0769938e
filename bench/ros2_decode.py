"""Decode speed of the two ROS 2 bag readers on one bag: rosbags and mcap-ros2-support.

Writes two bags (rosbags' writer, MCAP storage), each of ``sensor_msgs/msg/Image`` frames (rgb8)
with a ``sensor_msgs/msg/JointState`` and a ``std_msgs/msg/Float64MultiArray`` per frame:
``--frames`` camera frames of ``--height`` x ``--width``, and 20,000 frames of 1 x 1 (what
joint and command messages cost). Each library reads every message back (best of
``--repeat`` passes); the lines give messages per second and image megabytes per second. The
last line times what the importer does to each camera frame after decoding (crop, gray,
resize to 64 x 64: :func:`lgssm_ppl.ros2.messages.frame`), for scale.
docs/design/ros2-import.md reports the figures and the choice they support.
Run: ``python bench/ros2_decode.py [--frames 300] [--height 480] [--width 640]``.
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np


def write_bag(path: Path, frames: int, height: int, width: int) -> Path:
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    rng = np.random.default_rng(0)
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        img = w.add_connection("/camera", "sensor_msgs/msg/Image", typestore=ts)
        js = w.add_connection("/joints", "sensor_msgs/msg/JointState", typestore=ts)
        cmd = w.add_connection("/cmd", "std_msgs/msg/Float64MultiArray", typestore=ts)
        for k in range(frames):
            ns = k * 50_000_000
            header = T["std_msgs/msg/Header"](T["builtin_interfaces/msg/Time"](ns // 10**9, ns % 10**9), "cam")
            data = rng.integers(0, 256, height * width * 3, dtype=np.uint8)
            w.write(img, ns, ts.serialize_cdr(T["sensor_msgs/msg/Image"](
                header, height, width, "rgb8", 0, width * 3, data), "sensor_msgs/msg/Image"))
            w.write(js, ns, ts.serialize_cdr(T["sensor_msgs/msg/JointState"](
                header, ["a", "b"], np.zeros(2), np.zeros(2), np.zeros(0)), "sensor_msgs/msg/JointState"))
            layout = T["std_msgs/msg/MultiArrayLayout"]([], 0)
            w.write(cmd, ns, ts.serialize_cdr(T["std_msgs/msg/Float64MultiArray"](
                layout, np.zeros(2)), "std_msgs/msg/Float64MultiArray"))
    return path


def read_rosbags(path: Path) -> int:
    from rosbags.highlevel import AnyReader

    n = 0
    with AnyReader([path]) as reader:
        for conn, _, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.msgtype == "sensor_msgs/msg/Image":
                np.asarray(msg.data, np.uint8)
            n += 1
    return n


def read_mcap_ros2(path: Path) -> int:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    n = 0
    (mcap_file,) = sorted(path.glob("*.mcap"))
    with open(mcap_file, "rb") as f:
        for schema, _, _, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            if schema.name == "sensor_msgs/msg/Image":
                np.frombuffer(msg.data, np.uint8) if isinstance(msg.data, bytes) else np.asarray(msg.data, np.uint8)
            n += 1
    return n


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    for frames, height, width in ((args.frames, args.height, args.width), (20_000, 1, 1)):
        with tempfile.TemporaryDirectory() as tmp:
            bag = write_bag(Path(tmp) / "bag", frames, height, width)
            megabytes = frames * height * width * 3 / 1e6
            print(f"{frames} frames of {height}x{width}:")
            for name, read in (("rosbags", read_rosbags), ("mcap-ros2-support", read_mcap_ros2)):
                best = float("inf")
                for _ in range(args.repeat):
                    t0 = time.perf_counter()
                    n = read(bag)
                    best = min(best, time.perf_counter() - t0)
                print(f"  {name:18s} {n} messages in {best:.3f} s: {n / best:,.0f} msg/s, "
                      f"{megabytes / best:,.1f} MB/s of images")
    print(f"frame processing: {1e3 * time_frame(args.height, args.width, args.repeat):.1f} ms a "
          f"{args.height}x{args.width} rgb8 frame")


def time_frame(height: int, width: int, repeat: int) -> float:
    """Seconds :func:`lgssm_ppl.ros2.messages.frame` takes for one rgb8 frame (best of ``repeat``
    passes over 20 frames)."""
    from types import SimpleNamespace

    from lgssm_ppl.ros2.messages import frame

    data = np.random.default_rng(0).integers(0, 256, height * width * 3, dtype=np.uint8)
    msg = SimpleNamespace(encoding="rgb8", height=height, width=width, step=3 * width,
                          is_bigendian=0, data=data)
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(20):
            frame(msg, "sensor_msgs/msg/Image", 64, None)
        best = min(best, (time.perf_counter() - t0) / 20)
    return best


if __name__ == "__main__":
    main()
