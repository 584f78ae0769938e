"""Predictive skill against training time: the quality a CPU hour buys.

For every checkpoint given (e.g. snapshots of one run taken while it trained, or a run's
``checkpoint_step*.pt`` from ``train.keep_checkpoints=true``), score clean 20-step prediction
on held-out episodes with the state probe (:mod:`lgssm_ppl.evaluation.skill`) and read the
training wall time at that step from the run's ``metrics.jsonl``. Prints a table and draws the
mean state error at steps 10 and 20, with the last-frame and mean-frame baselines, against
training time.

    python bench/skill_curve.py --run logs/pendulum_cpu --train-data DATA --val-data VAL \
        --out skill_curve.png CKPT [CKPT ...]

``--collect-s`` adds the seconds the training episodes took to collect (``lgssm collect``'s wall
time, or ``timings_s.collect`` of a demo's ``results/demo.json``) to every point, so the curve
reads as time from an empty folder, collection included.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")


def _times(run: Path) -> dict:
    """step -> training seconds, from the run's metrics.jsonl; each ``--resume`` restarts its
    clock, so the times are summed across the invocations."""
    out, offset, last = {}, 0.0, None
    with open(run / "metrics.jsonl") as f:
        for line in f:
            r = json.loads(line)
            if "time" in r and "step" in r:
                t = float(r["time"])
                if last is not None and t < last[1] and int(r["step"]) > last[0]:
                    offset += last[1]  # a resumed invocation: its clock started again
                last = (int(r["step"]), t)
                out[int(r["step"])] = offset + t
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoints", nargs="*")
    p.add_argument("--run", required=True, help="run folder with metrics.jsonl")
    p.add_argument("--train-data", required=True, help="training episodes (fit the state probe)")
    p.add_argument("--val-data", required=True, help="held-out episodes")
    p.add_argument("--out", default="skill_curve.png")
    p.add_argument("--json", default=None, help="also write the table as JSON")
    p.add_argument("--replot", default=None, metavar="JSON", help="draw a table --json wrote; evaluate nothing")
    p.add_argument("--collect-s", type=float, default=0.0,
                   help="collection seconds added to every time (the curve from an empty folder)")
    args = p.parse_args(argv)

    import numpy as np
    import torch

    from lgssm_ppl.checkpoint import load_checkpoint
    from lgssm_ppl.evaluation.episodes import load_episodes
    from lgssm_ppl.evaluation.skill import SkillConfig, fit_probe, run_skill

    if args.replot:
        rows = json.loads(Path(args.replot).read_text())
        return _plot(rows, args.out, len(rows) and rows[0].get("episodes", 0))
    torch.set_num_threads(1)
    train = load_episodes([args.train_data], progress=False)
    val = load_episodes([args.val_data], progress=False)
    task = train[0].metadata.get("task", "pendulum")
    probe, mean_frame = fit_probe(train, task)
    times = _times(Path(args.run))
    rows = []
    for ck in args.checkpoints:
        model, meta = load_checkpoint(ck)
        step = int(meta["step"])
        t = min(times.items(), key=lambda kv: abs(kv[0] - step))[1] if times else float("nan")
        s = run_skill(model, val, probe, mean_frame, SkillConfig()).summary()
        rows.append({"checkpoint": str(ck), "step": step, "train_s": t + args.collect_s,
                     "collect_s": args.collect_s,
                     **{f"{name}@{k}": s[name]["mean"][k - 1] for name in ("model", "last frame", "mean frame",
                                                                           "reconstruction") for k in (10, 20)},
                     "within": s["model"]["within_all"], "blow_ups": s["model"]["blow_ups"],
                     "skill@10": s["skill"][9], "skill@20": s["skill"][19], "episodes": len(val)})
        r = rows[-1]
        print(f"step {step:6d}  {t / 60:6.1f} min  angle error @10 {r['model@10']:.3f}  @20 {r['model@20']:.3f}  "
              f"within {r['within']:.0%}  skill@10 {r['skill@10']:.2f}  @20 {r['skill@20']:.2f}  "
              f"blow-ups {r['blow_ups']}", flush=True)
    rows.sort(key=lambda r: r["step"])
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))

    return _plot(rows, args.out, len(val))


def _plot(rows, out, episodes) -> int:
    import numpy as np
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.6))
    minutes = np.array([r["train_s"] for r in rows]) / 60.0
    for k, style in ((10, "-"), (20, "--")):
        ax.plot(minutes, [r[f"model@{k}"] for r in rows], "o" + style, color="C0", label=f"model, step {k}")
        ax.plot(minutes, [r[f"last frame@{k}"] for r in rows], style, color="C3", lw=1, label=f"last frame, step {k}")
        ax.plot(minutes, [r[f"mean frame@{k}"] for r in rows], style, color="C7", lw=1, label=f"mean frame, step {k}")
        ax.plot(minutes, [r[f"reconstruction@{k}"] for r in rows], style, color="C2", lw=1,
                label=f"own reconstruction (bound), step {k}")
    collect = rows[0].get("collect_s", 0.0) if rows else 0.0
    ax.set_xlabel("training time on this machine (min)" if not collect else
                  f"time from an empty folder on this machine (min; collection {collect / 60:.1f})")
    ax.set_ylabel("mean state error of predicted frames (rad)")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2, loc="upper center", bbox_to_anchor=(0.5, -0.18))
    ax.set_title(f"Skill per CPU time ({episodes} held-out episodes, clean initial frames)", fontsize=9)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
