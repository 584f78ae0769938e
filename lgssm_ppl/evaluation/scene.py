"""Scene perturbations in evaluation: held-out episodes rendered again in a perturbed scene,
α's detection of the perturbed frames, and prediction from perturbed initial frames.

A scene perturbation needs the simulator at render time, so a logged episode cannot be
perturbed after the fact: :func:`render_scene_episodes` replays each episode (its task and
options, its seed, hence its start, and its logged controls) through
:func:`lgssm_ppl.rollout.run_episode` with the perturbation, writing a new log whose
``/camera/image`` is the perturbed view and ``/camera/image_clean`` the task's own. The physics
do not see the perturbation, so the clean frames must be the logged ones: an episode this
simulator does not reproduce is refused.

- :func:`scene_detection`: ROC AUC of α (eq. 13, one frame at a time, as
  :mod:`~lgssm_ppl.evaluation.ood`) separating every clean frame from every perturbed one, and
  from the perturbed frames whose system visibly changed: at least :data:`VISIBLE_SHARE` of
  the system's pixels changed by :data:`~lgssm_ppl.tasks.scene.plan.VISIBLE_LEVEL` gray
  levels or more.
- :func:`scene_prediction`: the paper's setting (frames 2 and 4 of the ``n_init`` initial
  frames perturbed, the others clean), filtered with and without α, predicted with the logged
  controls and scored on the state a probe reads from the predicted frames
  (:mod:`~lgssm_ppl.evaluation.skill`); clean initial frames with and without α beside them.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np

from lgssm_ppl.evaluation.episodes import clean_frames, load_episodes

__all__ = ["VISIBLE_SHARE", "PERTURBED_FRAMES", "render_scene_episodes", "scene_detection",
           "scene_prediction", "median_ci", "record_scene", "evaluate_scene"]

VISIBLE_SHARE = 0.10
"""Share of the system's pixels a frame must change visibly to count as visibly perturbed."""
PERTURBED_FRAMES = (2, 4)
"""Initial frames perturbed in the prediction experiment, numbered from 1 (the paper's)."""


class _Replay:
    """Drives :func:`run_episode` with an episode's logged controls."""

    name = "replay"

    def __init__(self, actions: np.ndarray):
        self._actions = np.asarray(actions, dtype=np.float64)

    def reset(self, task) -> None:
        pass

    def act(self, k, image_seen, clean_image):
        return self._actions[k], {}


def render_scene_episodes(episodes: Sequence, corruption, out_dir, progress: bool = True) -> list:
    """The ``episodes`` rendered again with the scene ``corruption`` into
    ``out_dir/episode_NNNNN.mcap``, read back (:class:`~lgssm_ppl.mcap_log.Episode` s).

    Raises:
        ValueError: ``corruption`` is not a scene kind, or an episode's replay does not give
            its logged frames.
    """
    from tqdm import tqdm

    from lgssm_ppl.plugins import TASKS
    from lgssm_ppl.rollout import episode_path, run_episode

    if not corruption.is_scene:
        raise ValueError(f"render_scene_episodes renders scene kinds; {corruption.kind!r} is "
                         "applied to finished frames (lgssm evaluate --corruptions)")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    tasks: dict = {}
    paths = []
    try:
        for i, ep in enumerate(tqdm(episodes, desc=f"render {corruption.kind}", unit="ep",
                                    disable=not progress)):
            meta = ep.metadata
            options = {k: v for k, v in (meta.get("task_options") or {}).items()
                       if k != "image_size"}
            key = (meta["task"], int(meta["image_shape"][-1]), repr(sorted(options.items())))
            if key not in tasks:
                tasks[key] = TASKS.create(meta["task"], image_size=key[1], **options)
            path = episode_path(out_dir, i)
            start = meta.get("start_state")
            rollout = run_episode(tasks[key], _Replay(ep.actions), ep.n_frames, path,
                                  int(meta["seed"]), corruption,
                                  start_state=None if start is None else np.asarray(start),
                                  metadata={"source": os.fspath(ep.path), "task_options": options})
            if not np.array_equal(rollout.clean_images, clean_frames(ep)):
                raise ValueError(f"{ep.path}: its seed and logged controls do not give its "
                                 "logged frames on this simulator, so its perturbed frames "
                                 "would show another episode; collect the episodes again "
                                 "with this version (lgssm collect)")
            paths.append(path)
    finally:
        for task in tasks.values():
            task.close()
    return load_episodes(paths, progress=False)


def _labels(ep) -> list:
    from lgssm_ppl.mcap_log import CORRUPTION_TOPIC

    return [payload for _, payload in ep.topics.get(CORRUPTION_TOPIC, [])]


def median_ci(values, level: float = 0.95, n_boot: int = 2000, seed: int = 0) -> tuple:
    """``(median, low, high)`` of ``values`` with a percentile-bootstrap interval."""
    v = np.asarray(values, dtype=np.float64).ravel()
    rng = np.random.default_rng(seed)
    boot = np.median(v[rng.integers(0, v.size, (n_boot, v.size))], axis=1)
    a = (1.0 - level) / 2.0
    return float(np.median(v)), float(np.quantile(boot, a)), float(np.quantile(boot, 1 - a))


def _auc_ci(clean: list, perturbed: list, n_boot: int = 300, seed: int = 0) -> tuple:
    """AUC of per-episode α arrays with an episode-bootstrap 95 % interval."""
    from lgssm_ppl.metrics import roc_auc

    pos, neg = np.concatenate(clean), np.concatenate(perturbed) if perturbed else np.zeros(0)
    if neg.size == 0:
        return None, None, None
    auc = roc_auc(pos, neg)
    rng = np.random.default_rng(seed)
    n = len(clean)
    boot = []
    for _ in range(n_boot):
        pick = rng.integers(0, n, n)
        p = np.concatenate([clean[i] for i in pick])
        q = np.concatenate([perturbed[i] for i in pick])
        if q.size:
            boot.append(roc_auc(p, q))
    return float(auc), float(np.quantile(boot, 0.025)), float(np.quantile(boot, 0.975))


def scene_detection(model, L_train: float, episodes: Sequence,
                    visible_share: float = VISIBLE_SHARE) -> dict:
    """α (eq. 13) of every clean and every perturbed frame of perturbed ``episodes`` and its
    ROC AUC (clean frames positive), over all perturbed frames and over the visibly changed
    ones, with episode-bootstrap intervals."""
    import torch

    from lgssm_ppl.evaluation.episodes import frames_tensor

    clean, pert, visible, fractions = [], [], [], []
    model.eval()
    with torch.no_grad():
        for ep in episodes:
            labels = _labels(ep)
            hit = np.array([lab["kind"] != "none" for lab in labels])
            seen = np.array([lab.get("system_visible_fraction", 0.0) >= visible_share
                             for lab in labels]) & hit
            a_clean = model.alpha(frames_tensor(clean_frames(ep))[:, None], L_train)[:, 0]
            a_seen = model.alpha(frames_tensor(ep.images)[:, None], L_train)[:, 0]
            a_clean, a_seen = a_clean.double().numpy(), a_seen.double().numpy()
            clean.append(a_clean)
            pert.append(a_seen[hit])
            visible.append(a_seen[seen])
            fractions += [lab.get("system_visible_fraction", 0.0) for lab in labels if lab["kind"] != "none"]
    auc, lo, hi = _auc_ci(clean, pert)
    vauc, vlo, vhi = _auc_ci(clean, visible)
    return {"auc": auc, "auc_low": lo, "auc_high": hi, "auc_visible": vauc,
            "auc_visible_low": vlo, "auc_visible_high": vhi,
            "frames": int(sum(p.size for p in pert)), "visible_frames": int(sum(v.size for v in visible)),
            "median_alpha_clean": float(np.median(np.concatenate(clean))),
            "median_alpha_perturbed": float(np.median(np.concatenate(pert))) if pert else None,
            "median_visible_fraction": float(np.median(fractions)) if fractions else None}


def scene_prediction(model, L_train: float, episodes: Sequence, probe, mean_frame,
                     n_init: int = 4, horizon: int = 20) -> dict:
    """Prediction from ``n_init`` initial frames with frames :data:`PERTURBED_FRAMES` as the
    perturbed episodes logged them, with and without α, and from the clean initial frames
    with and without α; per condition the episodes' mean state error over the horizon (the
    probe's unit), its median with a bootstrap interval, and the ratios."""
    from lgssm_ppl.evaluation.skill import SkillConfig, run_skill
    from lgssm_ppl.novelty import calibrated_plugin

    picks = [f - 1 for f in PERTURBED_FRAMES if f <= n_init]
    inputs = []
    for ep in episodes:
        x = clean_frames(ep)[:n_init].copy()
        x[picks] = ep.images[picks]
        inputs.append(x)
    feed = iter(inputs)

    def perturbed(x, rng):
        out = next(feed)
        return out

    config = SkillConfig(n_init=n_init, horizon=horizon)
    novelty = calibrated_plugin(model)
    runs = {
        "clean, without α": run_skill(model, episodes, probe, mean_frame, config),
        "clean, with α": run_skill(model, episodes, probe, mean_frame, config, None, L_train,
                                   use_alpha=True, novelty=novelty),
        "perturbed, with α": run_skill(model, episodes, probe, mean_frame, config, perturbed,
                                       L_train, use_alpha=True, novelty=novelty),
    }
    feed = iter(inputs)
    runs["perturbed, without α"] = run_skill(model, episodes, probe, mean_frame, config, perturbed)
    out = {"unit": runs["clean, with α"].unit, "label": runs["clean, with α"].label}
    for name, result in runs.items():
        per_episode = result.state_error["model"].mean(axis=1)
        med, lo, hi = median_ci(per_episode)
        out[name] = {"median": med, "low": lo, "high": hi, "mean": float(per_episode.mean())}
    base = out["clean, without α"]["median"]
    out["ratio with α / clean"] = out["perturbed, with α"]["median"] / base
    out["ratio without / with α"] = (out["perturbed, without α"]["median"]
                                     / out["perturbed, with α"]["median"])
    out["clean cost of α"] = out["clean, with α"]["median"] / base - 1.0
    return out


def record_scene(results: dict, run_dir, order: int = 40):
    """The ``scene`` report section: one row per perturbation kind of ``results`` (kind ->
    ``{"detection": scene_detection(...), "prediction": scene_prediction(...)}``)."""
    from lgssm_ppl.report import write_section

    rows = []
    for kind, r in results.items():
        d, p = r["detection"], r["prediction"]
        rows.append([kind, d["auc"], d["auc_visible"], d["visible_frames"], d["frames"],
                     p["perturbed, with α"]["median"], p["perturbed, without α"]["median"],
                     p["clean, without α"]["median"], p["ratio with α / clean"],
                     p["ratio without / with α"], p["clean cost of α"]])
    unit = next(iter(results.values()))["prediction"]["unit"] if results else ""
    return write_section(
        run_dir, "scene", "Scene perturbations", order=order,
        text=(f"Held-out episodes rendered again with each scene perturbation (every frame "
              f"perturbed, the clean render logged beside it). Detection: ROC AUC of α "
              f"separating clean from perturbed frames, over all of them and over those "
              f"whose system visibly changed (>= {VISIBLE_SHARE:.0%} of its pixels by >= 16 "
              f"gray levels). Prediction: frames {' and '.join(map(str, PERTURBED_FRAMES))} of "
              f"the initial frames perturbed, median over episodes of the mean state error "
              f"({unit}) over the horizon."),
        tables=[{"caption": "Per perturbation kind", "columns": [
            "kind", "AUC (all)", "AUC (visible)", "visible frames", "frames",
            "error with α", "error without α", "error clean", "with α / clean",
            "without / with α", "α's cost on clean"], "rows": rows}],
        data=results)


def evaluate_scene(ckpt, data, probe_data, corruptions: Sequence, out_dir,
                   episodes: int | None = None, progress: bool = True) -> dict:
    """``lgssm evaluate CKPT --scene-corrupt SPEC``: the episodes of folder ``data`` (the first
    ``episodes``) rendered again with each scene corruption into ``out_dir/scene/KIND/``,
    scored by :func:`scene_detection` and :func:`scene_prediction` (the state probe fitted on
    the clean frames of ``probe_data``); writes the ``scene`` report section of ``out_dir``.

    Returns:
        kind -> ``{"detection", "prediction", "corruption"}``.
    """
    from lgssm_ppl.checkpoint import load_checkpoint, resolve_checkpoint
    from lgssm_ppl.evaluation.skill import fit_probe
    from lgssm_ppl.plugins import TASKS

    if not corruptions:
        raise ValueError("--scene-corrupt: give at least one scene kind, e.g. kind=occluder")
    if probe_data is None:
        raise ValueError("--scene-corrupt needs --probe-data DIR: clean episodes of the task "
                         "(not the evaluated ones) for the state probe")
    model, meta = load_checkpoint(resolve_checkpoint(ckpt))
    if meta.get("L_train") is None:
        raise ValueError(f"checkpoint {os.fspath(ckpt)} has no α calibration (L_train); "
                         "calibrate it first (lgssm calibrate)")
    held_out = load_episodes([data], progress=progress)[:episodes]
    if len(held_out) < 2:
        raise ValueError(f"--scene-corrupt needs at least 2 episodes in {data}, got {len(held_out)}")
    task = held_out[0].metadata["task"]
    probe, mean_frame = fit_probe(load_episodes([probe_data], progress=progress), task)
    horizon = min(int(TASKS.get(task).evaluation_horizon), held_out[0].n_frames - 4)
    results = {}
    for corruption in corruptions:
        perturbed = render_scene_episodes(held_out, corruption,
                                          Path(out_dir) / "scene" / corruption.kind, progress)
        results[corruption.kind] = {
            "detection": scene_detection(model, float(meta["L_train"]), perturbed),
            "prediction": scene_prediction(model, float(meta["L_train"]), perturbed, probe,
                                           mean_frame, horizon=horizon),
            "corruption": str(corruption)}
    record_scene(results, out_dir)
    return results
