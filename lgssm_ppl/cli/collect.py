"""``lgssm collect``: exploration episodes of a task as MCAP logs (:func:`lgssm_ppl.rollout.collect`)."""
from __future__ import annotations

import argparse

from lgssm_ppl.cli import parse_options
from lgssm_ppl.rollout import collect
from lgssm_ppl.tasks.corruptions import Corruption


def run(args: argparse.Namespace) -> int:
    corruption = Corruption.parse(args.corrupt) if args.corrupt else None
    paths = collect(args.task, args.episodes, args.out, seed=args.seed, workers=args.workers,
                    n_frames=args.frames, corruption=corruption,
                    task_options=parse_options(args.option))
    print(f"wrote {len(paths)} episodes to {args.out}")
    return 0


def add_cli(subparsers) -> None:
    p = subparsers.add_parser(
        "collect",
        help="collect exploration episodes as MCAP logs",
        description="Collect random-exploration episodes of a task, one MCAP file per episode "
                    "(episode i uses seed SEED+i, whatever the number of workers).",
    )
    p.add_argument("task", help="task name (pendulum, ur10, a plugin), dmc:DOMAIN-TASK (a "
                   "dm-control suite task, e.g. dmc:cartpole-swingup) or gym:ENV_ID (a "
                   "Gymnasium environment, e.g. gym:Pendulum-v1)")
    p.add_argument("--episodes", type=int, required=True, help="number of episodes")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--seed", type=int, default=0, help="seed of episode 0 (default 0)")
    p.add_argument("--workers", type=int, default=1, help="processes (default 1)")
    p.add_argument("--frames", type=int, default=None,
                   help="frames per episode (default: the task's episode_length)")
    p.add_argument("--corrupt", default=None, metavar="SPEC",
                   help="corrupt what is logged as seen, e.g. 'kind=obstruction,N_o=2,D=2', or "
                        "perturb the scene the camera sees (never for training data), e.g. "
                        "'kind=occluder,N_o=2,D=4' (kinds occluder, lighting, camera_shake, "
                        "distractors, texture, motion_blur, sensor_noise; their parameters as "
                        "further KEY=VALUE)")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                   help="task option, e.g. exploration_std=0.5 (repeatable)")
    p.set_defaults(func=run)
