"""``lgssm train`` and ``lgssm calibrate``: the command line of :mod:`lgssm_ppl.train` and :mod:`lgssm_ppl.checkpoint`.

Kept apart from the training module so that ``lgssm --help`` does not import torch and Pyro.
"""
from __future__ import annotations

import argparse


class _OverridesParser(argparse.ArgumentParser):
    """argparse stops collecting positionals at the first option; this parser also takes the
    ``key=value`` overrides that follow the options (``lgssm train smoke --out X train.lr=1e-3``)."""

    def parse_known_args(self, args=None, namespace=None):
        ns, extras = super().parse_known_args(args, namespace)
        overrides = [a for a in extras if "=" in a and not a.startswith("-")]
        ns.overrides = [*getattr(ns, "overrides", []), *overrides]
        return ns, [a for a in extras if a not in overrides]


def _run_train(args: argparse.Namespace) -> int:
    import torch.distributed as torch_dist

    from lgssm_ppl.config import load_recipe
    from lgssm_ppl.train import train_model

    config = load_recipe(args.recipe, args.overrides)
    try:
        summary = train_model(config, args.data, args.out, resume=args.resume, device=args.device,
                              progress=not args.no_progress, init_from=args.init,
                              extra_data=args.extra_data)
    finally:
        if torch_dist.is_initialized():
            torch_dist.destroy_process_group()
    if summary["rank"] == 0 and summary.get("finished"):
        print(f"{config.name} already finished at step {summary['step']}; "
              f"{summary['checkpoint']} is unchanged")
    elif summary["rank"] == 0:
        val = summary["val"] or {}
        L_train = summary["L_train"]
        print(
            f"trained {config.name}: step {summary['step']} (epoch {summary['epoch']}), "
            f"{summary['seconds_per_step']:.3f} s/step, "
            f"val -ELBO {val.get('loss', float('nan')):.3f}, "
            f"L_train {'not measured' if L_train is None else f'{L_train:.6g}'}, "
            f"checkpoint {summary['checkpoint']}"
        )
    return 0


def _run_calibrate(args: argparse.Namespace) -> int:
    from lgssm_ppl.checkpoint import calibrate

    L_train = calibrate(args.checkpoint, args.data, device=args.device,
                        progress=not args.no_progress, quantile=args.quantile,
                        recon_quantile=args.recon_quantile)
    print(f"L_train = {L_train:.6g} written to {args.checkpoint}")
    from lgssm_ppl.checkpoint import novelty_calibration, read_checkpoint, resolve_checkpoint

    cal = novelty_calibration(read_checkpoint(resolve_checkpoint(args.checkpoint)))
    if cal is not None:
        print(f"novelty thresholds: {cal.summary()}")
    return 0


def _run_export(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from lgssm_ppl.checkpoint import export_checkpoint

    extra = {}
    if args.eval is not None:
        results = Path(args.eval) / "results"
        sections = {}
        for name in ("skill", "evaluate"):
            f = results / f"{name}.json"
            if not f.is_file():
                raise FileNotFoundError(f"--eval {args.eval}: no {f}; run `lgssm evaluate CKPT "
                                        f"--out {args.eval}` first")
            sections[name] = json.loads(f.read_text())["data"]
        extra["metrics_eval"] = {"skill": sections["skill"], **{
            k: v for k, v in sections["evaluate"].items() if k != "skill"}}
    path = export_checkpoint(args.checkpoint, args.out, **extra)
    print(f"exported {args.checkpoint} to {path} ({path.stat().st_size / 1e6:.2f} MB; weights, "
          "config, calibration" + (", evaluation metrics" if extra else "") + "; no optimiser state)")
    return 0


def add_cli(subparsers) -> None:
    """Add ``lgssm train``, ``lgssm calibrate`` and ``lgssm export``."""
    p = subparsers.add_parser(
        "train",
        help="train a recipe with Pyro SVI (collects the data first if needed)",
        description="Train a recipe with Pyro SVI; runs unchanged under torchrun --nproc_per_node N. "
        "RECIPE is a name from recipes/ (pendulum, ur10, smoke, ...) or the path of a .py file "
        "defining CONFIG.",
    )
    # add_parser builds a plain ArgumentParser; this one also accepts trailing overrides.
    p.__class__ = _OverridesParser
    p.add_argument("recipe", help="recipe name or path to a recipe .py file")
    p.add_argument("overrides", nargs="*", metavar="key=value",
                   help="config overrides, e.g. model.z_dim=4 train.lr=1e-3 train.max_steps=100")
    p.add_argument("--data", default=None, help="episodes directory (default OUT/episodes); "
                   "collected first when it holds no episodes")
    p.add_argument("--extra-data", action="append", default=[], metavar="DIR",
                   help="more episodes to train on, every window of them (repeatable): e.g. "
                        "the logs of `lgssm control` with the model (on-policy data); "
                        "validation and the alpha calibration stay on --data")
    p.add_argument("--out", default=None, help="run directory (default logs/<recipe name>)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    p.add_argument("--init", default=None, metavar="CKPT",
                   help="fine-tune: start from the weights of CKPT (a path or a pretrained name, "
                   "e.g. pendulum) with a fresh optimiser; its model config must be the recipe's")
    p.add_argument("--device", default="cpu", help="cpu or cuda (default cpu)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_run_train)

    c = subparsers.add_parser(
        "calibrate",
        help="recompute L_train (eq. 13) and the novelty calibration for a checkpoint",
        description="Measure L_train, the mean squared reconstruction error over the training "
        "split (eq. 13), and every calibrated novelty score's training quantile, and write them "
        "into the checkpoint atomically.",
    )
    c.add_argument("checkpoint", help="checkpoint .pt file")
    c.add_argument("--data", default=None, help="episodes directory (default: the checkpoint's)")
    c.add_argument("--device", default="cpu", help="cpu or cuda (default cpu)")
    c.add_argument("--quantile", type=float, default=None, metavar="Q",
                   help="share of clean training frames the scale and innovation scores "
                        "leave at alpha = 1 (default 0.99); lower detects more, costs clean "
                        "frames more")
    c.add_argument("--recon-quantile", type=float, default=None, metavar="Q",
                   help="the same for the recon score (default 0.9: its weight falls slowly "
                        "past the threshold)")
    c.add_argument("--no-progress", action="store_true", help="no progress bar")
    c.set_defaults(func=_run_calibrate)

    e = subparsers.add_parser(
        "export",
        help="write a calibrated checkpoint as a model to ship (no optimiser state)",
        description="Write CKPT's weights, config, L_train and novelty calibration to OUT, without "
        "optimiser or RNG state (it can be loaded and used, not resumed); --eval adds the metrics "
        "`lgssm evaluate` wrote into RUN_DIR (results/skill.json, results/evaluate.json).",
    )
    e.add_argument("checkpoint", help="calibrated checkpoint .pt file (lgssm calibrate)")
    e.add_argument("out", help="the .pt file to write (atomically)")
    e.add_argument("--eval", default=None, metavar="RUN_DIR",
                   help="folder of an `lgssm evaluate --out RUN_DIR` of this checkpoint")
    e.set_defaults(func=_run_export)
