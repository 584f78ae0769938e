"""Every NOVELTY plugin on every corruption kind: a README-ready table.

Per kind (:data:`lgssm_ppl.evaluation.robustness.DEFAULT_KINDS`) and plugin: ROC AUC of α
(clean vs corrupted frames), mean α of clean / corrupted frames, the state error at step 20 with
α / without (and as a multiple of the clean prediction), the paired difference with its 95 %
bootstrap CI, and blow-ups (:mod:`lgssm_ppl.evaluation.robustness`). A checkpoint without a
novelty calibration is calibrated in memory on ``--train-data`` first (the file is not written).

    python bench/novelty.py CKPT --train-data TRAIN_EPISODES --val-data HELD_OUT [--kinds a,b]
    python bench/novelty.py ur10 --train-data UR10_TRAIN --val-data UR10_VAL --horizon 6   # 15-frame episodes
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")


def main(argv=None) -> int:
    import torch

    from lgssm_ppl.checkpoint import load_checkpoint, measure_novelty
    from lgssm_ppl.evaluation.episodes import load_episodes
    from lgssm_ppl.evaluation.robustness import (COLUMNS, DEFAULT_KINDS, DEFAULT_PLUGINS,
                                                 RobustnessConfig, robustness, robustness_rows)

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoint")
    p.add_argument("--train-data", required=True, help="training episodes (state probe, calibration)")
    p.add_argument("--val-data", required=True, help="held-out episodes")
    p.add_argument("--kinds", default=",".join(DEFAULT_KINDS))
    p.add_argument("--plugins", default=",".join(DEFAULT_PLUGINS))
    p.add_argument("--probe-episodes", type=int, default=200, help="training episodes for the probe")
    p.add_argument("--n-boot", type=int, default=1000)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--n-init", type=int, default=8, help="frames filtered (default 8)")
    p.add_argument("--horizon", type=int, default=20, help="steps predicted (default 20; UR10: 6)")
    p.add_argument("--corrupt-at", default="5,7",
                   help="0-based initial frames corrupted (default 5,7: frames 6 and 8)")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    t0 = time.time()
    model, meta = load_checkpoint(args.checkpoint)
    if model.novelty_calibration is None or model.novelty_calibration.innovation is None:
        model.novelty_calibration = measure_novelty(model, meta["config"], Path(args.train_data), progress=False)
    train = load_episodes([args.train_data], progress=False)[: args.probe_episodes]
    val = load_episodes([args.val_data], progress=False)
    result = robustness(model, train, val, meta["config"].data.task,
                        plugins=args.plugins.split(","), kinds=args.kinds.split(","),
                        config=RobustnessConfig(n_init=args.n_init, horizon=args.horizon,
                                                corrupt_at=tuple(int(k) for k in args.corrupt_at.split(",")),
                                                n_boot=args.n_boot))
    c = result.config
    print(f"{args.checkpoint}: {len(val)} held-out episodes, frames {[k + 1 for k in c.corrupt_at]} of "
          f"{c.n_init} corrupted, step-{c.horizon} state error (rad); {time.time() - t0:.0f} s")
    print("| " + " | ".join(COLUMNS) + " |")
    print("|" + "---|" * len(COLUMNS))
    for row in robustness_rows(result):
        print("| " + " | ".join(map(str, row)) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
