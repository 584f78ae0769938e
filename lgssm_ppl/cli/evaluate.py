"""``lgssm evaluate CKPT``: section IV's experiments on a trained checkpoint
(:func:`lgssm_ppl.evaluation.evaluate.evaluate`)."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from lgssm_ppl.report import print_table


def _run_scene(args: argparse.Namespace) -> int:
    """``--scene-corrupt``: the held-out episodes rendered again in perturbed scenes."""
    from lgssm_ppl.evaluation.scene import evaluate_scene
    from lgssm_ppl.tasks.corruptions import Corruption

    corruptions = [Corruption.parse(spec) for spec in args.scene_corrupt]
    image = [c.kind for c in corruptions if not c.is_scene]
    if image:
        raise ValueError(f"--scene-corrupt takes scene kinds; {', '.join(image)} is applied to "
                         "finished frames: pass it to --corruptions")
    if args.data is None:
        raise ValueError("--scene-corrupt needs --data DIR: the held-out episodes to render again")
    out = args.out or str(Path("logs") / f"{Path(args.ckpt).stem}-scene")
    results = evaluate_scene(args.ckpt, args.data, args.probe_data, corruptions, out,
                             episodes=args.episodes)
    rows = [[kind, r["detection"]["auc"], r["detection"]["auc_visible"],
             r["prediction"]["perturbed, with α"]["median"],
             r["prediction"]["perturbed, without α"]["median"],
             r["prediction"]["clean, without α"]["median"]] for kind, r in results.items()]
    print_table({"columns": ["kind", "AUC (all)", "AUC (visible)", "error with α",
                             "error without α", "error clean"], "rows": rows})
    print(json.dumps({"out_dir": out}))
    return 0


def run(args: argparse.Namespace) -> int:
    # deferred: evaluation imports torch and Pyro
    import torch

    if args.scene_corrupt:
        torch.set_num_threads(max(1, min(torch.get_num_threads(), 4)))
        return _run_scene(args)

    from lgssm_ppl.evaluation.evaluate import EvaluationConfig, evaluate, headline_table
    from lgssm_ppl.evaluation.prediction import PredictionConfig

    torch.set_num_threads(max(1, min(torch.get_num_threads(), 4)))
    config = EvaluationConfig(
        data_dir=args.data, out_dir=args.out, split=args.split, episodes=args.episodes, seed=args.seed,
        n_init=args.n_init, horizon=args.horizon,
        corruptions=PredictionConfig.parse_corruptions(args.corruptions), ci=args.ci,
        latent=not args.no_latent, skill=not args.no_skill, robustness=args.robustness,
        probe_data=args.probe_data, L_train=args.L_train, relinearize_passes=args.relinearize_passes,
        relinearize_damping=args.relinearize_damping, mirror=args.mirror)
    result = evaluate(args.ckpt, config)
    print_table(headline_table(result))
    out = Path(result["out_dir"])
    print(f"\nevaluated {result['episodes']} episodes in {result['seconds']:.0f} s; report: {out / 'report.md'}")
    print(json.dumps({"out_dir": str(out)}))
    return 0


def add_cli(subparsers) -> None:
    p = subparsers.add_parser(
        "evaluate", help="section IV's prediction, latent and OOD experiments on a trained checkpoint",
        description="Prediction from corrupted initial frames with and without α, the latent-structure "
                    "figures and α's OOD ROC AUC, on the validation episodes of the checkpoint's data "
                    "split; writes figures/, results/*.json and report.md into the run folder.",
    )
    p.add_argument("ckpt", metavar="CKPT", help="checkpoint.pt written by lgssm train")
    p.add_argument("--data", default=None, metavar="DIR",
                   help="episodes folder (default: the one the checkpoint was trained on)")
    p.add_argument("--out", default=None, metavar="RUN_DIR", help="run folder (default: the checkpoint's folder)")
    p.add_argument("--split", choices=("val", "all"), default="val",
                   help="val: the checkpoint's validation split of DIR; all: every episode (a held-out folder)")
    p.add_argument("--episodes", type=int, default=None, metavar="N",
                   help="evaluate on the first N eligible episodes (default: all)")
    p.add_argument("--seed", type=int, default=0, help="seed of the corruptions")
    p.add_argument("--no-latent", action="store_true", help="skip the latent-structure figures")
    p.add_argument("--n-init", type=int, default=4, help="initial frames filtered")
    p.add_argument("--horizon", type=int, default=None,
                   help="predicted frames (default: the task's, pendulum 20, ur10 9)")
    p.add_argument("--corruptions", default="2=noise,4=obstruction", metavar="SPEC",
                   help="corrupted initial frames, FRAME=KIND,... numbered from 1 ('' for none)")
    p.add_argument("--ci", choices=("t", "bootstrap"), default="t", help="confidence-interval method")
    p.add_argument("--scene-corrupt", action="append", default=[], metavar="SPEC",
                   help="instead of section IV's experiments: render the episodes of --data "
                        "again in a perturbed scene (e.g. kind=occluder; repeatable) into "
                        "RUN_DIR/scene/KIND/ and report alpha's AUROC (all frames, visibly "
                        "changed ones) and prediction from frames 2 and 4 perturbed with and "
                        "without alpha, on the state (needs --probe-data)")
    p.add_argument("--probe-data", default=None, metavar="DIR",
                   help="episodes to fit the state probe of the skill section on (default: the training "
                        "split of the checkpoint's folder)")
    p.add_argument("--robustness", action="store_true",
                   help="also tabulate every novelty plugin on every corruption kind (minutes)")
    p.add_argument("--no-skill", action="store_true",
                   help="skip the skill section (state error of predicted frames against trivial baselines)")
    p.add_argument("--L-train", dest="L_train", type=float, default=None,
                   help="use this L̄_train instead of the checkpoint's (no calibration)")
    p.add_argument("--mirror", action="store_true",
                   help="skill section, mirror-symmetric tasks (the pendulum): predict each sequence "
                        "from its initial frames as seen and from their mirror image, and keep "
                        "the view whose filter explains the frames better (log-marginal)")
    p.add_argument("--relinearize-passes", type=int, default=None, metavar="N",
                   help="the most passes re-linearising the dynamics at down-weighted frames "
                        "(default: the model's, 20 for the shipped ones; 0: the plain filter)")
    p.add_argument("--relinearize-damping", type=float, default=None, metavar="D",
                   help="share of the way each pass leaves the points where they were, in [0, 1) "
                        "(default: the model's, 0.5 for the shipped ones; 0 with "
                        "--relinearize-passes 1: a single undamped pass)")
    p.set_defaults(func=run)
