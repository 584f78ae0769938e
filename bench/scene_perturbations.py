"""α and prediction under scene perturbations rendered by MuJoCo, per kind, on the pendulum and the UR10.

Per task: held-out exploration episodes and a separate probe set are collected; per scene kind
(:data:`lgssm_ppl.tasks.corruptions.SCENE_KINDS`, default parameters, every frame perturbed)
the held-out episodes are rendered again in the perturbed scene
(:func:`lgssm_ppl.evaluation.scene.render_scene_episodes`, the clean render beside each frame)
and scored with the shipped model: α's ROC AUC over all frames and over the frames whose system
visibly changed (>= 10 % of its pixels by >= 16 gray levels), and prediction at the paper's
setting (frames 2 and 4 of 4 perturbed) with and without α, on the state a nearest-frame probe
reads (median over episodes of the mean error over the horizon, bootstrap 95 % CI).

    nice -n 10 python bench/scene_perturbations.py --out RUNS/scene [--episodes 24] [--kinds a,b]

Writes ``OUT/results.json`` (what ``docs/scripts/scene_perturbations_page.py`` renders) and the
perturbed logs under ``OUT/TASK/KIND/``.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

TASKS = ("pendulum", "ur10")
HELD_OUT_SEED, PROBE_SEED = 900000, 910000


def main(argv=None) -> int:
    import torch

    from lgssm_ppl.checkpoint import load_checkpoint, resolve_checkpoint
    from lgssm_ppl.evaluation.episodes import load_episodes
    from lgssm_ppl.evaluation.scene import (render_scene_episodes, scene_detection,
                                            scene_prediction)
    from lgssm_ppl.evaluation.skill import fit_probe
    from lgssm_ppl.plugins import TASKS as REGISTRY
    from lgssm_ppl.rollout import collect
    from lgssm_ppl.tasks.corruptions import SCENE_KINDS, Corruption

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--tasks", default=",".join(TASKS))
    p.add_argument("--kinds", default=",".join(SCENE_KINDS))
    p.add_argument("--episodes", type=int, default=24, help="held-out episodes per task")
    p.add_argument("--probe-episodes", type=int, default=150, help="probe-set episodes per task")
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    path = out / "results.json"
    results = json.loads(path.read_text()) if path.is_file() else {}
    results.setdefault("settings", {"episodes": args.episodes, "probe_episodes": args.probe_episodes,
                                    "held_out_seed": HELD_OUT_SEED, "probe_seed": PROBE_SEED})
    for task in args.tasks.split(","):
        model, meta = load_checkpoint(resolve_checkpoint(task))
        options = {"image_size": int(model.config.image_size)}
        held = collect(task, args.episodes, out / task / "held_out", seed=HELD_OUT_SEED,
                       task_options=options, progress=False)
        probe_eps = collect(task, args.probe_episodes, out / task / "probe", seed=PROBE_SEED,
                            task_options=options, progress=False)
        held_out = load_episodes([str(f) for f in held], progress=False)
        probe, mean_frame = fit_probe(load_episodes([str(f) for f in probe_eps], progress=False), task)
        horizon = int(REGISTRY.get(task).evaluation_horizon)
        for kind in args.kinds.split(","):
            t0 = time.time()
            corruption = Corruption.parse(f"kind={kind}")
            perturbed = render_scene_episodes(held_out, corruption, out / task / kind, progress=False)
            rendered = time.time() - t0
            detection = scene_detection(model, float(meta["L_train"]), perturbed)
            prediction = scene_prediction(model, float(meta["L_train"]), perturbed, probe,
                                          mean_frame, horizon=horizon)
            results.setdefault(task, {})[kind] = {
                "detection": detection, "prediction": prediction, "corruption": str(corruption),
                "render_seconds": rendered, "seconds": time.time() - t0}
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(results, indent=1))
            d, q = detection, prediction
            print(f"{task} {kind}: AUC {d['auc']:.3f} (visible {d['auc_visible']}) frames "
                  f"{d['visible_frames']}/{d['frames']}; error with α "
                  f"{q['perturbed, with α']['median']:.4f}, without "
                  f"{q['perturbed, without α']['median']:.4f}, clean "
                  f"{q['clean, without α']['median']:.4f} {q['unit']} "
                  f"({time.time() - t0:.0f} s)", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
