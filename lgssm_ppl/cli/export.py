"""``lgssm export CKPT OUT``: a calibrated checkpoint as a model to ship
(:func:`lgssm_ppl.checkpoint.export_checkpoint`), with the metrics of its evaluation."""
from __future__ import annotations

import argparse
import json
from pathlib import Path


def _eval_metrics(run_dir: str, checkpoint: Path) -> dict:
    """The ``metrics_eval`` entry from the results of ``lgssm evaluate --out RUN_DIR``: its
    skill and evaluate sections, refused unless ``evaluate.json`` names ``checkpoint`` by
    the SHA-256 of its file (results of another checkpoint, or of this one before it changed)."""
    from lgssm_ppl.checkpoint import file_sha256

    results = Path(run_dir) / "results"
    sections = {}
    for name in ("skill", "evaluate"):
        f = results / f"{name}.json"
        if not f.is_file():
            raise FileNotFoundError(f"--eval {run_dir}: no {f}; run `lgssm evaluate {checkpoint} "
                                    f"--out {run_dir}` first")
        try:
            sections[name] = json.loads(f.read_text())["data"]
        except (ValueError, KeyError, TypeError):
            raise ValueError(f"--eval {run_dir}: {f} is not a report section of lgssm evaluate "
                             f"(no 'data'); run `lgssm evaluate {checkpoint} --out {run_dir}` again") from None
    evaluated = sections["evaluate"].get("checkpoint_sha256") if isinstance(sections["evaluate"], dict) else None
    if evaluated != file_sha256(checkpoint):
        which = (f"{sections['evaluate'].get('checkpoint')!r} (SHA-256 {evaluated[:12]}...)" if evaluated
                 else "a checkpoint it does not identify by SHA-256")
        raise ValueError(f"--eval {run_dir}: its results are of {which}, not of {checkpoint} as it is "
                         f"now; run `lgssm evaluate {checkpoint} --out DIR` and export with --eval DIR")
    return {"skill": sections["skill"], **{
        k: v for k, v in sections["evaluate"].items() if k != "skill"}}


def _data_counts(root: str, checkpoint: Path) -> dict:
    """``data`` and ``environment_steps`` entries counted from the episodes of ``root``, once
    they are shown to be exactly those the checkpoint was trained on (names, sizes, SHA-256):
    for a checkpoint written before its trainer counted them."""
    from lgssm_ppl.checkpoint import read_checkpoint
    from lgssm_ppl.dataset import (data_record, environment_steps, finished_episode_files,
                                   require_recorded_episodes)

    meta = read_checkpoint(checkpoint)
    record = meta.get("data") or {}
    if not record.get("sha256"):
        raise ValueError(f"--data {root}: {checkpoint} records no data fingerprint to check the "
                         "folder against")
    if record.get("extra"):
        raise ValueError(f"--data {root}: {checkpoint} was trained on extra data folders too; "
                         "its count cannot be taken from one folder")
    files = finished_episode_files(root)
    require_recorded_episodes(record, root, files, f"lgssm export --data: {checkpoint}")
    fresh = data_record(root, files)
    data = {**record, "control_steps": fresh["control_steps"],
            "environment_steps": fresh["environment_steps"]}
    return {"data": data,
            "environment_steps": environment_steps(data, meta.get("fine_tuned_from") or ())}


def run(args: argparse.Namespace) -> int:
    # deferred: checkpoints are read with torch
    from lgssm_ppl.checkpoint import export_checkpoint, resolve_checkpoint

    extra = {}
    if args.eval is not None:
        extra["metrics_eval"] = _eval_metrics(args.eval, resolve_checkpoint(args.checkpoint))
    if args.data is not None:
        extra.update(_data_counts(args.data, resolve_checkpoint(args.checkpoint)))
    path = export_checkpoint(args.checkpoint, args.out, **extra)
    print(f"exported {args.checkpoint} to {path} ({path.stat().st_size / 1e6:.2f} MB; weights, "
          "config, calibration" + (", evaluation metrics" if extra else "") + "; no optimiser state)")
    return 0


def add_cli(subparsers) -> None:
    e = subparsers.add_parser(
        "export",
        help="write a calibrated checkpoint as a model to ship (no optimiser state)",
        description="Write CKPT's weights, config, L_train and novelty calibration to OUT, without "
        "optimiser or RNG state (it can be loaded and used, not resumed); --eval adds the metrics "
        "`lgssm evaluate` wrote into RUN_DIR (results/skill.json, results/evaluate.json), once "
        "evaluate.json names CKPT by its SHA-256; --data records the environment steps of the "
        "episodes it was trained on.",
    )
    e.add_argument("checkpoint", help="calibrated checkpoint .pt file (lgssm calibrate)")
    e.add_argument("out", help="the .pt file to write (atomically)")
    e.add_argument("--eval", default=None, metavar="RUN_DIR",
                   help="folder of an `lgssm evaluate CKPT --out RUN_DIR` of this checkpoint")
    e.add_argument("--data", default=None, metavar="DIR",
                   help="the episodes CKPT was trained on (checked by SHA-256): record their "
                   "control and environment steps (meta['environment_steps']) for a checkpoint "
                   "trained before they were counted")
    e.set_defaults(func=run)
