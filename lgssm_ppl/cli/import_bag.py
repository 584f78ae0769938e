"""``lgssm import BAG``: a ROS 2 recording as episode logs (:func:`lgssm_ppl.ros2.importer.import_bag`)."""
from __future__ import annotations

import argparse
from pathlib import Path


def run(args: argparse.Namespace) -> int:
    # deferred: the importer reads bags with rosbags (the ros2 extra)
    from lgssm_ppl.ros2.importer import ImportSettings, import_bag, parse_crop, parse_names, summary_lines

    settings = ImportSettings(
        image_topic=args.image_topic, action_topic=args.action_topic, period=args.period,
        state_topic=args.state_topic, image_size=args.image_size, max_gap=args.max_gap,
        frames=args.frames, crop=parse_crop(args.crop), action_field=args.action_field,
        action_joints=parse_names(args.action_joints), state_joints=parse_names(args.state_joints),
        depth_max=args.depth_max, task=args.task, state_unit=args.state_unit)
    result = import_bag(args.bag, args.out, settings)
    du = len(result["action_names"])
    hint = (f"train on them with a recipe of model.u_dim={du} and model.image_size="
            f"{settings.image_size}, naming their task: lgssm train RECIPE --data {args.out} "
            f"data.task={settings.task}")
    for line in summary_lines(result, Path(args.out), settings, [hint]):
        print(line)
    return 0


def add_cli(subparsers) -> None:
    p = subparsers.add_parser(
        "import",
        help="import a ROS 2 bag (MCAP) as episode logs to train on",
        description="Read a ROS 2 bag (a directory with metadata.yaml, or one .mcap file) and "
                    "write its frames, commands and joint states as episode logs: resampled to "
                    "the control period (each frame the one nearest to the grid time, each "
                    "action the command in effect halfway to the next frame), split at frame "
                    "gaps over --max-gap, cut into episodes of --frames frames, cropped, grayed "
                    "and resized. The provenance (bag, topics, period, the spread of frame "
                    "gaps) is in each episode's metadata. Needs the ros2 extra.",
    )
    p.add_argument("bag", help="the bag directory or .mcap file")
    p.add_argument("--image-topic", required=True, metavar="T",
                   help="sensor_msgs/msg/Image (mono8, mono16, rgb8, bgr8, rgba8, bgra8, 16UC1) "
                        "or sensor_msgs/msg/CompressedImage (jpeg, png)")
    p.add_argument("--action-topic", required=True, metavar="T",
                   help="std_msgs/msg/Float64MultiArray, sensor_msgs/msg/JointState or "
                        "trajectory_msgs/msg/JointTrajectory commands")
    p.add_argument("--state-topic", default=None, metavar="T",
                   help="sensor_msgs/msg/JointState ground truth for evaluation (positions, "
                        "then velocities)")
    p.add_argument("--period", type=float, required=True, metavar="S",
                   help="control period in seconds: one frame and one action per period")
    p.add_argument("--out", required=True, help="folder for the episodes (new or empty)")
    p.add_argument("--image-size", type=int, default=64, metavar="N",
                   help="side of the model's square gray frames (default 64)")
    p.add_argument("--max-gap", type=float, default=None, metavar="S",
                   help="split where two frames are further apart (default: two periods)")
    p.add_argument("--frames", type=int, default=32, metavar="N",
                   help="frames per episode (default 32); shorter remainders are dropped")
    p.add_argument("--crop", default=None, metavar="X,Y,W,H",
                   help="source pixels to keep before resizing (default: the centred square)")
    p.add_argument("--action-field", default="auto", choices=("auto", "data", "velocity", "position", "effort"),
                   help="field of a JointState or JointTrajectory command (auto: data of a "
                        "MultiArray, else velocity)")
    p.add_argument("--action-joints", default=None, metavar="A,B",
                   help="the command's joints to keep, in this order (default: all)")
    p.add_argument("--state-joints", default=None, metavar="A,B",
                   help="the state's joints to keep, in this order (default: all)")
    p.add_argument("--state-unit", default="rad",
                   help="unit of the state's joint positions (default rad; m for prismatic "
                        "joints, REP 103); velocities are in UNIT/s")
    p.add_argument("--depth-max", type=float, default=None, metavar="V",
                   help="16-bit images: the raw value drawn white (default: the largest of the "
                        "recording's resized frames)")
    p.add_argument("--task", default="ros2",
                   help="task name written in the episodes (default ros2); train with data.task=NAME")
    p.set_defaults(func=run)
