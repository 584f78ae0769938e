"""``lgssm demo``: the whole pipeline on a CPU, from simulator to report, in about 4 minutes on 2 cores.

1. collect pendulum exploration episodes (training), held-out clean validation episodes, and
   validation episodes with logged obstructions (MCAP, ``/camera/image_clean`` alongside);
2. train a demo-sized model (the ``pendulum`` recipe, shrunk: :func:`demo_config`) for 3000
   optimiser steps, then calibrate ``L̄_train`` (eq. 13);
3. run the prediction experiment (section IV-A1: noise on frame 2, an obstruction on frame 4)
   with and without α, the latent-structure figures and the OOD AUC of α;
4. replay the obstructed logs offline with and without α;
5. write every figure, ``results/*.json`` and ``report.md`` under ``logs/demo-<time>/``.

On a 2-core AMD EPYC (AVX2) the full run takes 225 s (collection 26 s, training 168 s,
experiments 32 s); the training steps take most of it, so a busy machine is slower. ``--quick`` is the same pipeline at CI size, about 2 minutes: it trains for 35 s (at
most 400 steps), so its numbers follow the machine's speed.
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

__all__ = ["DemoSettings", "FULL", "QUICK", "demo_config", "run_demo", "DEMO_FILES", "headline_table"]


@dataclass(frozen=True)
class DemoSettings:
    """Sizes of one demo run.

    Attributes:
        train_episodes: exploration episodes to train on (32 frames each).
        val_episodes: held-out clean episodes for the experiments.
        corrupted_episodes: held-out episodes logged with obstructions, for the replay.
        train_seconds: wall-clock training budget (the run checkpoints when it is spent).
        max_steps: upper bound on optimiser steps.
        kl_anneal_steps: steps over which the KL weight rises from 0.01 to 1.
        dynamics_warmup_steps: steps before the dynamics (mixing) network joins.
        workers: collection processes.
    """

    train_episodes: int
    val_episodes: int
    corrupted_episodes: int
    train_seconds: float
    max_steps: int
    kl_anneal_steps: int
    dynamics_warmup_steps: int
    workers: int = 2


# FULL trains for 3000 optimiser steps, not for a time: training is deterministic given its
# steps, so every machine trains the same model and prints the same table; its time limit only
# guards a very slow machine. The KL weight is 1 from step 500 and the dynamics network trains
# from step 1000. QUICK trains for 35 s (at most 400 steps), so its numbers follow the
# machine's speed and load.
FULL = DemoSettings(train_episodes=384, val_episodes=48, corrupted_episodes=8,
                    train_seconds=1200.0, max_steps=3000, kl_anneal_steps=500,
                    dynamics_warmup_steps=1000)
QUICK = DemoSettings(train_episodes=24, val_episodes=8, corrupted_episodes=3, train_seconds=35.0,
                     max_steps=400, kl_anneal_steps=50, dynamics_warmup_steps=100)

# Files every demo run writes, relative to its folder (the test checks them all).
DEMO_FILES = (
    "checkpoint.pt",
    "metrics.jsonl",
    "curves.png",
    "figures/prediction_strip.png",
    "figures/prediction_mse.png",
    "figures/latent_space.png",
    "figures/predicted_latents.png",
    "figures/measurements.png",
    "figures/alpha_hist.png",
    "results/demo.json",
    "results/prediction.json",
    "results/latent.json",
    "results/ood.json",
    "results/skill.json",
    "figures/skill.png",
    "results/replay.json",
    "results/replay-no-alpha.json",
    "report.md",
)
_VAL_SEED, _CORRUPT_SEED = 1_000_000, 2_000_000
_FRAMES = 32  # n_init 4 + horizon 20 fits, as in the paper's pendulum episodes
# The released code's rectangles (sides 12-47 px, offsets 0-23 px on 64-px frames) halved for
# the demo's 32-px frames, so an obstruction covers the same fraction of the view.
_SMALL_OBSTRUCTION = {"min_side": 6, "max_side": 23, "max_offset": 11}


def demo_config(settings: DemoSettings, name: str = "demo"):
    """The ``pendulum`` recipe shrunk to train visibly within minutes on a CPU.

    The paper's conv nets need 64x64 frames and over a second per step on a CPU, so the demo's
    minutes would buy a few hundred steps; 32x32 frames with the fully connected
    encoder/decoder keep the pendulum's pole visible at a small fraction of that cost, so the
    minutes go to thousands of steps. 8 base matrices and a 32-unit GRU; windows of 16 frames
    as in the paper, so the dynamics are fitted over the stretch the 20-step prediction needs.
    """
    from lgssm_ppl.config import load_recipe

    return load_recipe("pendulum", [
        f"name={name}",
        "model.image_size=32", "data.image_size=32",
        "model.encoder=mlp", "model.decoder=mlp",
        "model.num_bases=8", "model.rnn_hidden=32",
        "model.conv_bf16=false",
        # R = 0.05 I, not 1.0: with R = I the filter takes each frame as much noisier than the
        # encoder reads it, and the velocity it infers from 4 frames is poor
        # (docs/design/demo-noise.md)
        "model.R_init=0.05",
        # cross-entropy keeps a gradient of (x - x_hat) on the few pole pixels; the summed squared
        # error's sigmoid gradient vanished and the decoder settled on the average frame
        "model.likelihood=bernoulli",
        f"data.episodes={settings.train_episodes}", f"data.frames={_FRAMES}",
        "data.window=16", "data.stride=2", "data.val_fraction=0.1",
        # 1e-3, not the paper's 3e-4: that rate is sized for 65k steps of 6.4 M conv parameters,
        # while these ~0.1 M parameters get a few thousand steps and must settle in the first
        # few hundred, before the KL weight reaches 1 and the dynamics network joins
        "train.batch_size=32", "train.lr=1e-3",
        f"train.max_steps={settings.max_steps}", f"train.max_time_s={settings.train_seconds}",
        f"train.dynamics_warmup_steps={settings.dynamics_warmup_steps}",
        # KL weight from 0.01: the encoder becomes informative before the prior pulls q(a|x) in
        f"train.kl_anneal_steps={settings.kl_anneal_steps}", "train.kl_anneal_start=0.01",
        # a quarter of the frames left out of each window (neither reconstructed nor measured),
        # so the dynamics learn to carry the state across gaps (docs/design/demo-noise.md)
        "train.frame_dropout=0.25",
        "train.eval_every=250", "train.val_size=64", "train.checkpoint_every=250", "train.log_every=10",
    ])


def _collect(task: str, n: int, out: Path, seed: int, workers: int, corruption=None, image_size: int = 32):
    from lgssm_ppl.rollout import collect

    return collect(task, n, out, seed=seed, workers=min(workers, n), n_frames=_FRAMES,
                   corruption=corruption, task_options={"image_size": image_size})


def run_demo(out_dir=None, settings: DemoSettings = FULL, seed: int = 0, progress: bool = True) -> dict:
    """Run the demo pipeline (module docstring) into ``out_dir`` (default ``logs/demo-<time>``).

    Returns:
        ``{"out_dir", "seconds", "prediction": summary, "auc": {...}, "replay": {...}}``.
    """
    from lgssm_ppl.checkpoint import load_checkpoint
    from lgssm_ppl.evaluation.episodes import load_episodes
    from lgssm_ppl.evaluation.evaluate import run_experiments, run_skill_section, skill_summary
    from lgssm_ppl.evaluation.prediction import PredictionConfig
    from lgssm_ppl.evaluation.replay import replay, write_replay_section
    from lgssm_ppl.report import write_report, write_section
    from lgssm_ppl.tasks.corruptions import Corruption
    from lgssm_ppl.training.calibrate import calibrate
    from lgssm_ppl.training.metrics_log import draw_curves
    from lgssm_ppl.training.trainer import train_model

    t0 = time.perf_counter()
    out = Path(out_dir) if out_dir is not None else Path("logs") / time.strftime("demo-%Y%m%d-%H%M%S")
    if (out / "checkpoint.pt").exists():
        raise ValueError(f"{out} already holds a demo run; choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    config = demo_config(settings, name=out.name)
    size = config.model.image_size
    say = print if progress else (lambda *a, **k: None)
    say(f"lgssm demo: writing to {out}")

    # 1. data: training episodes in the layout `lgssm train` expects, held-out ones beside them
    _collect("pendulum", settings.train_episodes, out / "episodes", config.data.collect_seed,
             settings.workers, image_size=size)
    _collect("pendulum", settings.val_episodes, out / "validation", _VAL_SEED + seed, settings.workers,
             image_size=size)
    obstruction = Corruption(kind="obstruction", N_o=3, D=2, first=2, **_SMALL_OBSTRUCTION)
    _collect("pendulum", settings.corrupted_episodes, out / "corrupted", _CORRUPT_SEED + seed,
             settings.workers, corruption=obstruction, image_size=size)
    t_data = time.perf_counter() - t0

    # 2. train and calibrate α
    summary = train_model(config, data_dir=out / "episodes", out_dir=out, progress=progress)
    t_train = time.perf_counter() - t0 - t_data
    if summary["L_train"] is None:
        # a run stopped by its time budget is resumable and so left uncalibrated
        calibrate(summary["checkpoint"], out / "episodes", progress=progress)
    model, meta = load_checkpoint(summary["checkpoint"])
    L_train = meta["L_train"]

    # 3. experiments on the held-out episodes (obstructions scaled to the 32-px frames)
    val = load_episodes([out / "validation"], progress=progress)
    pconf = PredictionConfig(seed=seed, options=tuple(_SMALL_OBSTRUCTION.items()))
    prediction, ood = run_experiments(model, L_train, val, out, pconf, progress=progress)
    # the state read from predicted frames against trivial baselines, by a probe fitted on the
    # training episodes
    train_eps = load_episodes([out / "episodes"], progress=progress)
    skill = skill_summary(run_skill_section(model, L_train, train_eps, val, out, pconf, "pendulum"))

    # 4. offline replay of the obstructed logs, with and without α
    replays = {}
    for use_alpha, name in ((True, "replay"), (False, "replay-no-alpha")):
        r = replay([out / "corrupted"], summary["checkpoint"], use_alpha=use_alpha, progress=progress)
        write_replay_section(r, out / "results" / f"{name}.json")
        replays[name] = r["summary"]
    seconds = time.perf_counter() - t0
    result = {
        "out_dir": str(out),
        "seconds": seconds,
        "timings_s": {"collect": t_data, "train": t_train, "experiments": seconds - t_data - t_train},
        "train": {"steps": summary["step"], "L_train": L_train, "val": summary["val"]},
        "settings": dataclasses.asdict(settings),
        "prediction": prediction.summary(),
        "auc": ood.auc,
        "skill": skill,
        "replay": {k: {"filtered_mse": v["filtered_mse"], "filtered_mse_corrupted": v["filtered_mse_corrupted"]}
                   for k, v in replays.items()},
    }
    write_section(out, "demo", "Demo run", order=0, text=_demo_text(result),
                  tables=[headline_table(result)], data=result)
    draw_curves(out)
    write_report(out)
    return result


def headline_table(result: dict) -> dict:
    """The demo's headline table (report-section form) of a :func:`run_demo` result."""
    from lgssm_ppl.evaluation.evaluate import headline_rows

    rp = result["replay"]
    rows = headline_rows(result["prediction"], result["auc"], skill=result.get("skill"))
    rows += [[f"replay of obstructed logs: filtered MSE on corrupted frames, {'with' if k == 'replay' else 'without'} α",
              v["filtered_mse_corrupted"], ""] for k, v in rp.items()]
    return {"caption": "Demo headline numbers (95% CI over validation episodes)",
            "columns": ["measure", "value", "95% CI"], "rows": rows}


def _demo_text(result: dict) -> str:
    s, t = result["settings"], result["timings_s"]
    return (f"{s['train_episodes']} training episodes, {result['train']['steps']} optimiser steps "
            f"({t['train']:.0f} s), L̄_train = {result['train']['L_train']:.4g}; experiments on "
            f"{s['val_episodes']} held-out episodes. Wall time {result['seconds']:.0f} s "
            f"(collect {t['collect']:.0f} s, train {t['train']:.0f} s, experiments {t['experiments']:.0f} s). "
            "Go further: `lgssm train pendulum` for the paper's recipe.")
