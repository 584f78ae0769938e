"""``lgssm export-ros2 EPISODES --out BAG``: episode logs as a ROS 2 bag (:func:`lgssm_ppl.ros2.exporter.export_ros2`)."""
from __future__ import annotations

import argparse


def run(args: argparse.Namespace) -> int:
    # deferred: the exporter writes bags with rosbags (the ros2 extra)
    from lgssm_ppl.ros2.exporter import export_ros2

    result = export_ros2(args.episodes, args.out)
    topics = ", ".join(f"{topic} {n}" for topic, n in result["messages"].items())
    print(f"wrote {result['episodes']} episodes ({result['duration_s']:.2f} s) to the ROS 2 bag "
          f"{result['bag']}: {topics}")
    return 0


def add_cli(subparsers) -> None:
    p = subparsers.add_parser(
        "export-ros2",
        help="write episode logs as a ROS 2 bag (MCAP)",
        description="Write episode logs (of lgssm collect, control or import) as one ROS 2 bag: "
                    "a directory with metadata.yaml and an MCAP file of CDR messages, which "
                    "ros2 bag info, rosbags and Foxglove open. Frames are sensor_msgs/msg/Image "
                    "(mono8), the state sensor_msgs/msg/JointState, actions, plans and latents "
                    "std_msgs/msg/Float64MultiArray, alpha and rewards std_msgs/msg/Float64; "
                    "episodes follow one another in time. Needs the ros2 extra.",
    )
    p.add_argument("episodes", nargs="+", metavar="EPISODES",
                   help="episode folders or .mcap episode logs")
    p.add_argument("--out", required=True, metavar="BAG", help="the bag directory to create")
    p.set_defaults(func=run)
