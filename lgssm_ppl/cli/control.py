"""``lgssm control``: closed-loop latent MPC from images (:mod:`lgssm_ppl.control`), and its
printed tables. The controller's settings are ``key=value`` overrides of the task's
:class:`~lgssm_ppl.control.config.ControlConfig`; the flags say what to run."""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from lgssm_ppl.cli import OverridesParser, parse_options
from lgssm_ppl.control.config import (DEFAULT_CLASSES, DEFAULT_STEPS, ControlConfig,
                                      control_keys, control_recipe, key_help)
from lgssm_ppl.plugins import TASKS

__all__ = ["add_cli"]


def _floats(text: str, what: str) -> list[float]:
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"{what}: expected comma-separated numbers, got {text!r}") from None


def _classes(text: str) -> list[tuple[int, int]]:
    try:
        pairs = [tuple(int(v) for v in item.split("x")) for item in text.split(",") if item]
    except ValueError:
        pairs = []
    if not pairs or any(len(p) != 2 for p in pairs):
        raise ValueError(f"--classes: expected N_oxD pairs like '1x1,2x2', got {text!r}")
    return pairs


def _run_task(args: argparse.Namespace) -> str:
    """The task a run uses: the one named, or the one it declares to run instead
    (``Task.control_task``, and ``Task.experiment_task`` for ``--experiment``)."""
    declared = TASKS.get(args.task)
    target = declared.control_task
    if args.experiment and declared.experiment_task is not None:
        target = declared.experiment_task
    if target is None or target == args.task:
        return args.task
    which = "experiment_task" if args.experiment else "control_task"
    print(f"lgssm control: --task {args.task}{' --experiment' if args.experiment else ''} "
          f"runs task {target} (task {args.task}'s {which})", file=sys.stderr)
    return target


def run(args: argparse.Namespace) -> int:
    if args.threads < 1:
        raise ValueError(f"--threads: expected >= 1, got {args.threads}")
    task = _run_task(args)
    config = control_recipe(task).override(args.overrides)  # checked before torch loads
    task_options = parse_options(args.option)
    goal = None if args.goal in (None, "default") else tuple(_floats(args.goal, "--goal"))
    # deferred: the controller imports torch and the simulator
    import torch

    from lgssm_ppl.checkpoint import is_pretrained, resolve_checkpoint
    from lgssm_ppl.control.runner import (ExperimentSpec, RunSpec, run_control,
                                          run_control_experiment)
    from lgssm_ppl.control.tables import format_experiment, format_table
    from lgssm_ppl.tasks.corruptions import Corruption

    # Batch-one inference gains nothing from intra-op threads; extra threads only spin against
    # the simulator and renderer.
    torch.set_num_threads(args.threads)
    corruption = Corruption.parse(args.corrupt) if args.corrupt else None
    checkpoint = str(resolve_checkpoint(args.checkpoint))
    # a shipped model's folder is the package's: its logs go under logs/ instead
    out = args.out or (os.path.join("logs", f"{Path(checkpoint).stem}-control")
                       if is_pretrained(checkpoint) else
                       os.path.dirname(os.path.abspath(checkpoint)))
    default_limit = TASKS.get(task).torque_limit
    if default_limit is not None and task_options.get("torque_limit") not in (None, default_limit):
        print(f"lgssm control: torque_limit={task_options['torque_limit']} is not task "
              f"{task}'s own bound ({default_limit:g}): report these results apart from its "
              "benchmark's", file=sys.stderr)
    spec = RunSpec(checkpoint, task, out, episodes=args.episodes, steps=args.steps,
                   seed=args.seed, goal=goal, corruption=corruption,
                   use_alpha=not args.no_alpha, task_options=task_options)
    if args.experiment:
        experiment = ExperimentSpec(n_trials=args.trials, classes=tuple(_classes(args.classes)),
                                    repeats=args.repeats,
                                    kind=corruption.kind if corruption else "obstruction")
        print(format_experiment(run_control_experiment(spec, experiment, config)))
        print(f"logs: {os.path.join(out, 'control')}; box plots: "
              f"{os.path.join(out, 'figures', 'tracking_costs.png')}; report section: "
              f"{os.path.join(out, 'results', 'control.json')} (lgssm report {out})",
              file=sys.stderr)
        return 0
    print(format_table(run_control(spec, config)))
    figures = [os.path.join(out, name) for name in ("balance.png", "swingup.png",
                                                      "prediction_strip.png")
               if os.path.isfile(os.path.join(out, name))]
    print(f"logs: {os.path.join(out, 'control')} (open the .mcap files in Foxglove)"
          + (f"; figures: {', '.join(figures)}" if figures else ""), file=sys.stderr)
    return 0


def _settings_help() -> str:
    """The ``key=value`` settings, from :class:`ControlConfig` (its defaults: the paper's)."""
    defaults = ControlConfig()
    lines = ["controller settings (key=value, after the checkpoint or the flags; the task's "
             "control recipe recipes/control/<task>.py sets its own values, shown here are "
             "the paper's defaults):"]
    for key, tp in control_keys(defaults).items():
        value = defaults
        for part in key.split("."):
            value = getattr(value, part)
        kind = getattr(tp, "__name__", str(tp).replace("typing.", ""))
        lines.append(f"  {key} ({kind}, {value!r}): {key_help(key)}")
    return "\n".join(lines)


class _Formatter(argparse.RawDescriptionHelpFormatter):
    """Lists the registered tasks in ``--task``'s help when the help is shown (the registry
    imports the simulator; ``lgssm --help`` does not)."""

    def _get_help_string(self, action):
        text = super()._get_help_string(action)
        if action.dest == "task":
            text += f": {', '.join(TASKS.names())}; or {', '.join(TASKS.patterns())}"
        return text


def add_cli(subparsers) -> None:
    p = subparsers.add_parser(
        "control",
        help="closed-loop latent MPC from images, logged to MCAP",
        description="Run closed-loop episodes with the latent MPC of eq. 14 (section III-C): the "
                    "controller sees only (optionally corrupted) images; each episode is logged "
                    "to OUT/control/episode_NNNNN.mcap with /latent, /alpha and /mpc/plan, and "
                    "the tracking cost sum_k ||q_goal - q_k||^2 is printed per episode. "
                    "Example: lgssm control pendulum --task pendulum_balance planner.horizon=20",
        epilog=_settings_help(),
        formatter_class=_Formatter,
    )
    # add_parser builds a plain ArgumentParser; this one also accepts trailing overrides.
    p.__class__ = OverridesParser
    p.add_argument("checkpoint", help="checkpoint file (from lgssm train, with L_train) or a "
                   "shipped model's name")
    p.add_argument("overrides", nargs="*", metavar="key=value",
                   help="controller settings, e.g. planner.horizon=20 cost=latent "
                        "views.mirror=false catch.enabled=false (listed below)")
    p.add_argument("--task", required=True,
                   help="task to control (a task may declare another to run for it: "
                        "pendulum runs the swing-up, or with --experiment balance); registered "
                        "tasks")
    p.add_argument("--goal", default=None, metavar="STATE",
                   help="goal ground-truth state or positions, comma-separated (default: the "
                        "task's goal_state())")
    p.add_argument("--corrupt", default=None, metavar="SPEC",
                   help="corrupt the images the controller sees, e.g. 'N_o=2,D=2' (obstruction) "
                        "or 'kind=drop,N_o=1,D=3', or perturb the scene its camera sees, e.g. "
                        "'kind=occluder,N_o=2,D=3' (scene kinds: occluder, lighting, "
                        "camera_shake, distractors, texture, motion_blur, sensor_noise; "
                        "--experiment runs a kind with its default parameters)")
    p.add_argument("--no-alpha", action="store_true",
                   help="weigh every measurement by 1 (the paper's 'without')")
    p.add_argument("--episodes", type=int, default=None,
                   help="episodes (default: one per start configuration, or 1)")
    p.add_argument("--steps", type=int, default=DEFAULT_STEPS,
                   help=f"control steps per episode (default {DEFAULT_STEPS}, section IV-B)")
    p.add_argument("--out", default=None,
                   help="output directory (default: the checkpoint's directory)")
    p.add_argument("--seed", type=int, default=0, help="seed of episode 0 (default 0)")
    p.add_argument("--experiment", action="store_true",
                   help="run the section IV-B ablation instead: every start configuration x "
                        "occlusion class x repeat, with and without alpha under one seed (the "
                        "corruption kind comes from --corrupt, default obstruction)")
    classes = ",".join(f"{n}x{d}" for n, d in DEFAULT_CLASSES)
    p.add_argument("--classes", default=classes, metavar="N_OxD,...",
                   help=f"occlusion classes for --experiment (default {classes})")
    p.add_argument("--trials", type=int, default=10,
                   help="random starts for --experiment on a task without fixed start "
                        "configurations (pendulum_balance; default 10)")
    p.add_argument("--repeats", type=int, default=5,
                   help="runs per trial and class for --experiment (default 5)")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                   help="task option, e.g. lead_in=6 or start_fraction=0.5 for pendulum_balance "
                        "(repeatable; the model's image size is kept)")
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads (default 1: fastest for one image per step)")
    p.set_defaults(func=run)
