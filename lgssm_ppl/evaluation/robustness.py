"""Robustness per corruption kind, for every novelty plugin side by side.

For each held-out episode the first ``n_init`` frames are filtered through
:meth:`~lgssm_ppl.model.LatentDynamicsModel.filter_images` and ``horizon`` steps predicted with
the logged controls. Per corruption kind (:data:`lgssm_ppl.tasks.corruptions.KINDS`) the frames
``corrupt_at`` (0-based) of that window are corrupted (``swap`` draws from the other episodes),
and per NOVELTY plugin it reports

* the ROC AUC of α separating the clean run's frames from the corrupted frames
  (:func:`lgssm_ppl.metrics.roc_auc`, ties ½), and the mean α of the clean frames;
* the state error at step ``horizon`` (the skill's state probe) with α and without, their paired
  difference with a 95 % bootstrap CI over episodes, and blow-ups
  (:func:`lgssm_ppl.evaluation.skill.blow_ups`).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from lgssm_ppl.evaluation.episodes import check_lengths, clean_frames, frames_tensor
from lgssm_ppl.evaluation.skill import SkillConfig, fit_probe, run_skill
from lgssm_ppl.metrics import roc_auc
from lgssm_ppl.report import write_section
from lgssm_ppl.tasks.corruptions import Corruption

__all__ = ["RobustnessConfig", "RobustnessResult", "robustness", "robustness_rows",
           "record_robustness", "corrupt_window", "DEFAULT_KINDS", "DEFAULT_PLUGINS"]

DEFAULT_KINDS = ("noise", "obstruction", "drop", "occlusion_black", "occlusion_grey", "blur",
                 "defocus", "overexpose", "underexpose", "gain", "salt_pepper", "stripes", "stale",
                 "swap")
DEFAULT_PLUGINS = ("paper", "released", "recon", "scale", "innovation", "combined", "combined_share")


@dataclass(frozen=True)
class RobustnessConfig:
    n_init: int = 8
    horizon: int = 20
    corrupt_at: tuple = (5, 7)
    level: float = 0.95
    n_boot: int = 2000
    seed: int = 0
    batch_size: int = 16
    options: dict = field(default_factory=dict)


@dataclass
class RobustnessResult:
    """``rows``: one dict per (kind, plugin) with ``auc``, ``alpha_clean`` (mean α of clean
    frames), ``alpha_corrupt`` (mean α of corrupted frames), ``err_alpha``, ``err_plain``,
    ``err_clean`` (mean state error at the last step: with α on corrupted frames, without α on
    corrupted frames, with α on clean frames), ``diff`` and ``diff_ci`` (paired with - without),
    ``blow_ups`` (with α) and ``blow_ups_plain``, ``changed`` (share of corrupted frames that
    differ from their clean frame in any pixel; the others are undetectable in principle) and
    ``auc_changed`` (the AUC over the changed ones); ``clean``: per plugin, the clean run's
    ``alpha_clean``, ``err_alpha`` and ``err_plain``."""

    config: RobustnessConfig
    rows: list
    clean: dict
    unit: str  # the state probe's error unit (StateProbe.unit)


def corrupt_window(frames: np.ndarray, kind: str, at: Sequence[int], rng: np.random.Generator,
                   donor: np.ndarray | None = None, options: dict | None = None) -> np.ndarray:
    """A copy of uint8 ``frames (T, H, W)`` with exactly the frames ``at`` corrupted by ``kind``,
    the plan applied frame by frame in order (so ``stale`` sees the earlier frames)."""

    plan = Corruption(kind=kind, N_o=None, **(options or {})).plan(
        frames.shape[0], frames.shape[1:], rng, donor)
    out = frames.copy()
    for k in range(frames.shape[0]):
        y = plan.apply(k, frames[k])
        if k in at:
            out[k] = y
    return out


def _paired_ci(d: np.ndarray, c: RobustnessConfig) -> tuple[float, float]:
    rng = np.random.default_rng(c.seed)
    boot = d[rng.integers(0, d.shape[0], size=(c.n_boot, d.shape[0]))].mean(1)
    return tuple(float(v) for v in np.quantile(boot, [0.5 - c.level / 2, 0.5 + c.level / 2]))


def _alphas(model, inputs: np.ndarray, u, plugin: str, batch_size: int) -> np.ndarray:
    out = []
    with torch.no_grad():
        for s in range(0, inputs.shape[0], batch_size):
            x = frames_tensor(inputs[s:s + batch_size])
            out.append(model.filter_images(x, u[s:s + batch_size], True, plugin)[1].double().numpy())
    return np.concatenate(out)


def robustness(model, train_episodes: Sequence, episodes: Sequence, task: str,
               plugins: Sequence[str] = DEFAULT_PLUGINS, kinds: Sequence[str] = DEFAULT_KINDS,
               config: RobustnessConfig = RobustnessConfig(), progress: bool = False) -> RobustnessResult:
    """Every plugin on every kind (module docstring); the model needs its novelty calibration
    (:func:`lgssm_ppl.load_checkpoint` of a calibrated checkpoint)."""
    from tqdm import tqdm

    c = config
    n = c.n_init
    check_lengths(episodes, n + c.horizon, "the robustness experiment")
    probe, mean_frame = fit_probe(train_episodes, task)
    sc = SkillConfig(n_init=n, horizon=c.horizon, level=c.level, n_boot=c.n_boot, seed=c.seed,
                     batch_size=c.batch_size)
    clean = np.stack([clean_frames(ep)[:n] for ep in episodes])
    u = torch.from_numpy(np.stack([ep.actions[:n - 1] for ep in episodes]).astype(np.float32))
    model.eval()

    def final_step(result):
        return result.state_error["model"][:, -1], int(result.blow_ups.get("model", 0))

    plain_clean, _ = final_step(run_skill(model, episodes, probe, mean_frame, sc, novelty=plugins[0],
                                          use_alpha=False))
    clean_rows, alpha_clean = {}, {}
    for p in plugins:
        alpha_clean[p] = _alphas(model, clean, u, p, c.batch_size)
        err, bu = final_step(run_skill(model, episodes, probe, mean_frame, sc, novelty=p, use_alpha=True))
        clean_rows[p] = {"alpha_clean": float(alpha_clean[p].mean()), "err_alpha": float(err.mean()),
                         "err_plain": float(plain_clean.mean()), "blow_ups": bu,
                         "diff_ci": _paired_ci(err - plain_clean, c)}
    rows = []
    for kind in tqdm(kinds, desc="robustness", unit="kind", disable=not progress):
        def corrupt(x, rng, kind=kind):
            # donors: the other episodes' frames (a swap from another episode)
            others = [e for e in clean if not np.array_equal(e, x)]
            donor = np.concatenate(others) if others else None
            return corrupt_window(x, kind, c.corrupt_at, rng, donor, c.options)

        rng = np.random.default_rng(sc.seed)
        inputs = np.stack([corrupt(x, rng) for x in clean])
        plain, bu_plain = final_step(run_skill(model, episodes, probe, mean_frame, sc, corrupt,
                                               novelty=plugins[0], use_alpha=False))
        at = list(c.corrupt_at)
        # a corrupted frame equal to its clean one, pixel for pixel (a black occluder on the
        # black background, dead rows where the pole is not), changes nothing any model could
        # see: undetectable in principle. The AUC over the frames that did change is kept too.
        changed = (inputs[:, at] != clean[:, at]).any((-2, -1))
        for p in plugins:
            alpha = _alphas(model, inputs, u, p, c.batch_size)
            err, bu = final_step(run_skill(model, episodes, probe, mean_frame, sc, corrupt,
                                           novelty=p, use_alpha=True))
            rows.append({"kind": kind, "plugin": p,
                         "auc": float(roc_auc(alpha_clean[p].ravel(), alpha[:, at].ravel())),
                         "changed": float(changed.mean()),
                         "auc_changed": (float(roc_auc(alpha_clean[p].ravel(), alpha[:, at][changed]))
                                         if changed.any() else float("nan")),
                         "alpha_clean": clean_rows[p]["alpha_clean"],
                         "alpha_corrupt": float(alpha[:, at].mean()),
                         "err_alpha": float(err.mean()), "err_plain": float(plain.mean()),
                         "err_clean": clean_rows[p]["err_alpha"], "diff": float((err - plain).mean()),
                         "diff_ci": _paired_ci(err - plain, c), "blow_ups": bu, "blow_ups_plain": bu_plain})
    return RobustnessResult(c, rows, clean_rows, probe.unit)


def robustness_rows(result: RobustnessResult) -> list:
    """README-ready rows ``[kind, plugin, AUC, mean α clean / corrupted, step-H error with α /
    without / clean, paired diff [CI], blow-ups with / without]``."""
    out = []
    for p, r in result.clean.items():
        lo, hi = r["diff_ci"]
        out.append(["clean", p, "", "", f"{r['alpha_clean']:.3f}",
                    f"{r['err_alpha']:.3f} / {r['err_plain']:.3f} "
                    f"({r['err_alpha'] / max(r['err_plain'], 1e-12) - 1:+.1%} with α)",
                    f"{r['err_alpha'] - r['err_plain']:+.3f} [{lo:+.3f}, {hi:+.3f}]", f"{r['blow_ups']}"])
    for r in result.rows:
        lo, hi = r["diff_ci"]
        out.append([r["kind"], r["plugin"], f"{r['auc']:.3f}",
                    f"{r['changed']:.0%}: {r['auc_changed']:.3f}",
                    f"{r['alpha_clean']:.3f} / {r['alpha_corrupt']:.3f}",
                    f"{r['err_alpha']:.3f} / {r['err_plain']:.3f} ({r['err_alpha'] / max(r['err_clean'], 1e-12):.2f}x clean)",
                    f"{r['diff']:+.3f} [{lo:+.3f}, {hi:+.3f}]", f"{r['blow_ups']} / {r['blow_ups_plain']}"])
    return out


COLUMNS = ["kind", "plugin", "AUROC", "frames changed: AUROC on them", "mean α clean / corrupted", "state err step H: α / no α",
           "paired α − no α [95% CI]", "blow-ups α / no α"]


def record_robustness(result: RobustnessResult, run_dir, order: int = 32) -> dict:
    """Write the ``robustness`` report section (the table of :func:`robustness_rows`)."""
    c = result.config
    return write_section(
        Path(run_dir), "robustness", "Robustness per corruption kind and novelty plugin", order=order,
        text=(f"{c.n_init} frames filtered (frames {', '.join(str(k + 1) for k in c.corrupt_at)} corrupted) "
              f"through model.filter_images with each novelty plugin, {c.horizon} steps predicted; "
              "AUROC of α separating the clean run's frames from the corrupted ones; state error "
              f"({result.unit}, state probe) at step {c.horizon}, with and without α, paired difference with a "
              f"{c.level:.0%} bootstrap CI over episodes."),
        tables=[{"caption": "Per kind and plugin", "columns": COLUMNS, "rows": robustness_rows(result)}],
        data={"rows": result.rows, "clean": result.clean})
