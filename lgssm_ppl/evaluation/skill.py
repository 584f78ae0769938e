"""Predictive skill: the state read from predicted frames, against trivial baselines.

Pixel MSE cannot show skill on the pendulum (the pole covers ~2 % of the pixels, so an
all-black frame scores well). This module reads the *state* back from frames with a
:class:`StateProbe` fitted on training frames and their logged ``/state``, and scores an
open-loop prediction (filter ``n_init`` frames, roll out ``horizon`` steps with the logged
controls, decode) per prediction step against four baselines:

* ``black``: an all-black frame;
* ``mean frame``: the mean training frame;
* ``last frame``: the last observed (clean) frame, held;
* ``reconstruction``: the model's own reconstruction of the true frame (the bound: what the
  decoder and the probe can show at best).

Per step it reports the mean and median state error with 95 % bootstrap CIs, the fraction of
frames within a tolerance, the pixel MSE, a skill score ``1 - err_model / err_best_trivial``
(``> 0`` beats every trivial baseline) and a blow-up count.

What the probe reads and its tolerance are the task's declaration (``Task.probe``, a
:class:`~lgssm_ppl.tasks.base.ProbeSpec`): a frame's error is the mean absolute error over the
coordinates it reads, in their unit (periodic ones wrapped, ``|wrap(θ̂ - θ)|``), or, where they
do not share one unit and one tolerance, the mean of each error over its tolerance (unit
"tolerances"), with each coordinate's own error in its own unit beside it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch

from lgssm_ppl import plots
from lgssm_ppl.evaluation.episodes import (check_lengths, clean_frames, corrupt_frames,
                                           frames_tensor as to_t)
from lgssm_ppl.novelty import calibrated_plugin
from lgssm_ppl.report import write_section
from lgssm_ppl.tasks.base import require_mirror_symmetric

__all__ = ["probe_declaration", "StateProbe", "SkillConfig", "SkillResult",
           "BASELINES", "TRIVIAL", "SKILL_CONDITIONS", "run_skill", "blow_ups", "skill_score",
           "fit_probe", "skill_experiment", "skill_rows", "skill_headline_rows", "record_skill"]

BASELINES = ("black", "mean frame", "last frame", "reconstruction")
# A predicted frame is a blow-up when its pixel MSE is this many times the all-black frame's
# (a frame that has left the data: near-white, or full of ghost poles).
BLOW_UP_FACTOR = 3.0


def _wrap(x: np.ndarray) -> np.ndarray:
    return (x + np.pi) % (2.0 * np.pi) - np.pi


def _as_pixels(frames) -> np.ndarray:
    """uint8 ``(*b, H, W)`` or float ``(*b, [1,] H, W)`` in [0, 1] -> float32 ``(N, H*W)`` in [0, 1]."""
    x = np.asarray(frames)
    if x.dtype == np.uint8:
        x = x.astype(np.float32) / 255.0
    x = x.astype(np.float32, copy=False).reshape(-1, x.shape[-2] * x.shape[-1])
    return x if x.flags.writeable else x.copy()


def probe_declaration(task):
    """``(ProbeSpec, coordinates)`` of ``task`` (a registered task's name or a ``Task``
    class): what its state probe reads and the coordinates of its state; a task that declares
    no probe is a ``ValueError`` saying how to declare one."""
    from lgssm_ppl.plugins import TASKS

    cls = TASKS.get(task) if isinstance(task, str) else task
    if cls.probe is None:
        raise ValueError(
            f"task {cls.name!r} declares no state probe, which the skill evaluation reads the state "
            f"of predicted frames with: set probe = ProbeSpec(reads=(coordinates one frame "
            f"shows), tolerance=(one per coordinate)) on the task class, or evaluate with "
            f"--no-skill")
    return cls.probe, tuple(cls.coordinates)


class StateProbe:
    """Reads the state a frame shows by its nearest training frame (Euclidean, in pixels).

    Args:
        frames: uint8 ``(N, H, W)`` training frames (clean).
        states: ``(N, Ds)`` their logged ground truth.
        task: the registered task's name, or its class (what to read: its ``probe``
            declaration).
        max_frames: fit on at most this many frames (an even subsample), to bound memory.

    Attributes:
        names, units, tolerances: the coordinates read, their units and tolerances.
        unit: the unit of :meth:`error` (the coordinates' shared one, or ``"tolerances"``).
        tolerance: the error at which a frame is still within (1 in ``"tolerances"``).
        label: what the error measures, for table labels.
    """

    def __init__(self, frames: np.ndarray, states: np.ndarray, task: str, max_frames: int = 40_000):
        spec, coordinates = probe_declaration(task)
        by_name = {c.name: (i, c) for i, c in enumerate(coordinates)}
        frames, states = np.asarray(frames), np.asarray(states, dtype=np.float64)
        if frames.ndim != 3 or states.ndim != 2 or frames.shape[0] != states.shape[0]:
            raise ValueError(f"StateProbe needs frames (N, H, W) and states (N, Ds), got "
                             f"{frames.shape} and {states.shape}")
        if frames.shape[0] > max_frames:
            keep = np.linspace(0, frames.shape[0] - 1, max_frames).round().astype(int)
            frames, states = frames[keep], states[keep]
        if states.shape[1] != len(coordinates):
            raise ValueError(f"StateProbe: task {task!r} has {len(coordinates)} state "
                             f"coordinates, the logged states {states.shape[1]}")
        self.task = task if isinstance(task, str) else task.name
        self.dims = tuple(by_name[n][0] for n in spec.reads)
        self.wrap = tuple(by_name[n][1].periodic for n in spec.reads)
        self.names = tuple(spec.reads)
        self.units = tuple(by_name[n][1].unit for n in spec.reads)
        self.tolerances = tuple(float(t) for t in spec.tolerance)
        # one unit and one tolerance: errors in that unit; otherwise each over its tolerance
        self.normalised = len(set(self.units)) > 1 or len(set(self.tolerances)) > 1
        self.unit = "tolerances" if self.normalised else self.units[0]
        self.tolerance = 1.0 if self.normalised else self.tolerances[0]
        self.label = spec.label or (self.names[0].replace("_", " ") if len(self.names) == 1
                                    else "mean " + ", ".join(self.names))
        self.states = states[:, list(self.dims)]
        self._shape = tuple(frames.shape[-2:])
        self._bank = torch.from_numpy(_as_pixels(frames))
        self._sq = self._bank.square().sum(1)

    def __call__(self, frames) -> np.ndarray:
        """State ``(*b, len(dims))`` of each frame ``(*b, H, W)`` (uint8 or float in [0, 1])."""
        x = np.asarray(frames)
        if x.ndim < 2 or x.shape[-2:] != self._shape:
            raise ValueError(f"StateProbe: got frames of shape {x.shape}, expected (*b, "
                             f"{self._shape[0]}, {self._shape[1]}) (drop the channel axis)")
        batch = x.shape[:-2]
        q = torch.from_numpy(_as_pixels(x))
        idx = np.empty(q.shape[0], dtype=np.int64)
        for s in range(0, q.shape[0], 1024):
            c = q[s:s + 1024]
            d = self._sq[None, :] - 2.0 * c @ self._bank.T  # |c|² is the same for every column
            idx[s:s + 1024] = d.argmin(1).numpy()
        return self.states[idx].reshape(*batch, len(self.dims))

    def coordinate_errors(self, estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
        """Absolute error ``(*b, d)`` of each coordinate read, in its own unit (wrapped ones
        the short way round), of ``estimate (*b, d)`` against logged ``truth (*b, Ds)``."""
        t = np.asarray(truth, dtype=np.float64)[..., list(self.dims)]
        diff = np.asarray(estimate, dtype=np.float64) - t
        diff = np.where(np.asarray(self.wrap), _wrap(diff), diff)
        return np.abs(diff)

    def error(self, estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
        """Per-frame state error ``(*b,)`` in :attr:`unit` of ``estimate (*b, d)`` against
        logged ``truth (*b, Ds)``: the mean over the coordinates read, each over its
        tolerance where they do not share one unit and one tolerance."""
        err = self.coordinate_errors(estimate, truth)
        if self.normalised:
            err = err / np.asarray(self.tolerances)
        return err.mean(-1)


def skill_score(model_error, trivial_errors: dict) -> np.ndarray:
    """``1 - err_model / min(err of each trivial baseline)``, elementwise (per step): 0 is as good
    as the best trivial predictor, 1 is perfect, negative is worse than a trivial one."""
    best = np.min(np.stack([np.asarray(v, dtype=np.float64) for v in trivial_errors.values()]), 0)
    return 1.0 - np.asarray(model_error, dtype=np.float64) / best


TRIVIAL = ("black", "mean frame", "last frame")


def blow_ups(frame_mse: np.ndarray, black_mse: np.ndarray) -> np.ndarray:
    """Per sequence: did any predicted frame's MSE exceed :data:`BLOW_UP_FACTOR` x the
    all-black frame's at that step? ``(N, H)`` -> bool ``(N,)``."""
    return (np.asarray(frame_mse) > BLOW_UP_FACTOR * np.asarray(black_mse)).any(-1)


@dataclass(frozen=True)
class SkillConfig:
    """``mirror``: predict from the initial frames as seen and from their mirror image
    (flipped left-right, controls negated; tasks whose ``mirror_symmetric`` is true) and keep,
    per sequence, the view whose filter has the larger log-marginal of the initial frames
    (eq. 9); a mirrored prediction is flipped back. As ``lgssm control``'s mirror policy."""

    n_init: int = 4
    horizon: int = 20
    level: float = 0.95
    n_boot: int = 2000
    seed: int = 0
    batch_size: int = 16
    mirror: bool = False


@dataclass
class SkillResult:
    """Per-step state errors and pixel MSE of the model and the baselines.

    Attributes:
        state_error: predictor -> ``(N, horizon)`` state error of each predicted frame.
        mse: predictor -> ``(N, horizon)`` pixel MSE against the true frames.
        tolerance: the "within" threshold, in ``unit``.
        blow_ups: predictor -> number of sequences that blew up (:func:`blow_ups`).
        task: the registered task's name.
        unit: the unit of ``state_error`` (the probe's :attr:`StateProbe.unit`).
        label: what the state error measures (``"angle"``), for table labels.
        coordinates: where the probe reads coordinates of different units or tolerances,
            name -> ``(unit, tolerance, predictor -> (N, horizon) error in that unit)``.
    """

    config: SkillConfig
    state_error: dict
    mse: dict
    tolerance: float
    blow_ups: dict
    task: str
    unit: str
    label: str
    # with config.mirror: the share of sequences predicted in the mirrored view
    mirrored: Optional[float] = None
    coordinates: dict = field(default_factory=dict)

    def step_table(self, steps: Sequence[int] = (1, 5, 10, 20)) -> list:
        """Rows ``[predictor, step, mean, mean CI, median, median CI, within, mse]``."""
        rows = []
        for name, err in self.state_error.items():
            for s in steps:
                if s > err.shape[1]:
                    continue
                e = err[:, s - 1]
                m, lo, hi, med, mlo, mhi = _mean_median_ci(e, self.config)
                rows.append([name, s, m, (lo, hi), med, (mlo, mhi), float((e <= self.tolerance).mean()),
                             float(self.mse[name][:, s - 1].mean())])
        return rows

    def summary(self) -> dict:
        """predictor -> per-step mean / median (with CIs), within-tolerance fractions, MSE,
        blow-ups; plus ``"skill"`` against the best trivial baseline per step."""
        out = {}
        for name, err in self.state_error.items():
            stats = [_mean_median_ci(err[:, k], self.config) for k in range(err.shape[1])]
            out[name] = {
                "mean": [s[0] for s in stats], "mean_low": [s[1] for s in stats],
                "mean_high": [s[2] for s in stats], "median": [s[3] for s in stats],
                "median_low": [s[4] for s in stats], "median_high": [s[5] for s in stats],
                "within": (err <= self.tolerance).mean(0).tolist(),
                "within_all": float((err <= self.tolerance).mean()),
                "mse": self.mse[name].mean(0).tolist(),
                "blow_ups": int(self.blow_ups.get(name, 0)),
            }
        out["skill"] = skill_score(out["model"]["mean"], {b: out[b]["mean"] for b in TRIVIAL}).tolist()
        out["tolerance"] = self.tolerance
        out["task"] = self.task
        out["unit"] = self.unit
        out["label"] = self.label
        if self.coordinates:
            out["coordinates"] = {
                name: {"unit": unit, "tolerance": tol,
                       **{p: {"mean": e.mean(0).tolist(),
                              "within_all": float((e <= tol).mean())} for p, e in errs.items()}}
                for name, (unit, tol, errs) in self.coordinates.items()}
        out["mirrored"] = self.mirrored
        out["episodes"] = int(self.state_error["model"].shape[0])
        return out


def _mean_median_ci(e: np.ndarray, c: SkillConfig):
    rng = np.random.default_rng(c.seed)
    idx = rng.integers(0, e.shape[0], size=(c.n_boot, e.shape[0]))
    boot = e[idx]
    q = [0.5 - c.level / 2, 0.5 + c.level / 2]
    mlo, mhi = np.quantile(boot.mean(1), q)
    dlo, dhi = np.quantile(np.median(boot, 1), q)
    return float(e.mean()), float(mlo), float(mhi), float(np.median(e)), float(dlo), float(dhi)


def run_skill(model, episodes: Sequence, probe: StateProbe, mean_frame: np.ndarray,
              config: SkillConfig = SkillConfig(), corrupt=None, L_train: float | None = None,
              use_alpha: bool = False, progress: bool = False, novelty: str | None = None) -> SkillResult:
    """Score open-loop prediction from ``n_init`` frames of each episode on the state.

    Args:
        model: a trained model (its public ``encode``, ``alpha``, ``filter``, ``predict``,
            ``decode``).
        episodes: logged episodes with at least ``n_init + horizon`` frames.
        probe: reads the state from frames.
        mean_frame: uint8 or float ``(H, W)``, the mean training frame.
        corrupt: optional ``f(frames uint8 (n_init, H, W), rng) -> corrupted`` for the inputs.
        L_train, use_alpha: weight the initial frames by the model's α (needs ``L_train``).
        novelty: filter through :meth:`~lgssm_ppl.model.LatentDynamicsModel.filter_images`
            with this NOVELTY plugin (its stored calibration; ``L_train`` unused) instead.
    """
    c = config
    n, H = c.n_init, c.horizon
    check_lengths(episodes, n + H, "the skill experiment")
    if c.mirror:
        require_mirror_symmetric(probe.task, "mirror=True", repr(probe.task))
    clean = np.stack([clean_frames(ep)[: n + H] for ep in episodes])
    u_all = torch.from_numpy(np.stack([ep.actions[: n + H - 1] for ep in episodes]).astype(np.float32))
    truth_states = np.stack([ep.states[n: n + H] for ep in episodes])
    rng = np.random.default_rng(c.seed)
    inputs = clean[:, :n].copy()
    if corrupt is not None:
        inputs = np.stack([corrupt(x, rng) for x in inputs])
    pred_frames, recon_frames, mirrored = [], [], []
    model.eval()

    def filtered(x, u):
        if novelty is not None:
            return model.filter_images(x, u, use_alpha, novelty)[0]
        a, _ = model.encode(x)
        return model.filter(a, u, model.alpha(x, L_train) if use_alpha else None)

    with torch.no_grad():
        for s in range(0, len(episodes), c.batch_size):
            x = to_t(inputs[s:s + c.batch_size])
            u = u_all[s:s + c.batch_size]
            post = filtered(x, u[:, : n - 1])
            images = model.predict(post, u[:, n - 1:]).images
            if c.mirror:  # the view the model explains better, per sequence
                post_m = filtered(x.flip(-1), -u[:, : n - 1])
                chosen = post_m.log_marginal > post.log_marginal
                images_m = model.predict(post_m, -u[:, n - 1:]).images.flip(-1)
                images = torch.where(chosen.view(-1, *([1] * (images.dim() - 1))), images_m, images)
                mirrored.append(chosen.numpy())
            pred_frames.append(images.float().clamp(0, 1).squeeze(-3).numpy())
            xt = to_t(clean[s:s + c.batch_size, n:])
            recon_frames.append(model.decode(model.encode(xt)[0]).float().clamp(0, 1).squeeze(-3).numpy())
    truth = clean[:, n:].astype(np.float32) / 255.0
    mf = np.asarray(mean_frame, dtype=np.float32)
    mf = mf / 255.0 if np.asarray(mean_frame).dtype == np.uint8 else mf
    N = len(episodes)
    frames = {
        "model": np.concatenate(pred_frames),
        "black": np.zeros_like(truth),
        "mean frame": np.broadcast_to(mf, truth.shape),
        "last frame": np.broadcast_to(clean[:, n - 1:n].astype(np.float32) / 255.0, truth.shape),
        "reconstruction": np.concatenate(recon_frames),
    }
    state_error, mse, per_coordinate = {}, {}, {}
    constant = {"black", "mean frame"}  # one frame for every step: read its state once
    for name, f in frames.items():
        mse[name] = ((f - truth) ** 2).mean((-2, -1)).astype(np.float64)
        est = probe(f[:1, :1]) if name in constant else probe(f)
        est = np.broadcast_to(est, (*truth.shape[:2], est.shape[-1]))
        state_error[name] = probe.error(est, truth_states)
        if probe.normalised:
            per_coordinate[name] = probe.coordinate_errors(est, truth_states)
    bu = {name: int(blow_ups(m, mse["black"]).sum()) for name, m in mse.items()}
    coordinates = {n: (u, t, {p: e[..., i] for p, e in per_coordinate.items()})
                   for i, (n, u, t) in enumerate(zip(probe.names, probe.units, probe.tolerances))
                   } if probe.normalised else {}
    return SkillResult(c, state_error, mse, probe.tolerance, bu, probe.task, probe.unit,
                       probe.label, float(np.concatenate(mirrored).mean()) if mirrored else None,
                       coordinates)


SKILL_CONDITIONS = ("clean", "corrupted, with α", "corrupted, without α")


def fit_probe(train_episodes: Sequence, task: str, max_frames: int = 40_000):
    """A :class:`StateProbe` and the mean frame (float ``(H, W)`` in [0, 1]) from training
    episodes (their clean frames and logged ``/state``)."""

    frames = np.concatenate([clean_frames(ep) for ep in train_episodes])
    states = np.concatenate([ep.states for ep in train_episodes])
    return StateProbe(frames, states, task, max_frames), frames.mean(0, dtype=np.float64) / 255.0


def skill_experiment(model, L_train: float, train_episodes: Sequence, episodes: Sequence, task: str,
                     corruptions=((2, "noise"), (4, "obstruction")), options: dict | None = None,
                     config: SkillConfig = SkillConfig()) -> dict:
    """:func:`run_skill` from clean initial frames (no α), and from initial frames with
    ``corruptions`` (frame numbers from 1, as :class:`PredictionConfig`) with and without α.

    α is the model's own robust pipeline (:meth:`filter_images` with its configured NOVELTY
    plugin) where the model carries that plugin's calibration; a model calibrated with
    ``L̄_train`` alone gets eq. 13 from ``L_train``.

    Returns:
        condition (:data:`SKILL_CONDITIONS`) -> :class:`SkillResult`; the baselines of each
        are scored on the same episodes.
    """

    probe, mean_frame = fit_probe(train_episodes, task)
    which = {f - 1: k for f, k in corruptions}
    corrupt = lambda x, rng: corrupt_frames(x, which, rng, options)  # noqa: E731
    return {
        "clean": run_skill(model, episodes, probe, mean_frame, config),
        "corrupted, with α": run_skill(model, episodes, probe, mean_frame, config, corrupt,
                                       L_train, use_alpha=True, novelty=calibrated_plugin(model)),
        "corrupted, without α": run_skill(model, episodes, probe, mean_frame, config, corrupt),
    }


def skill_rows(results: dict, steps: Sequence[int] = (1, 5, 10, 20)) -> list:
    """Table rows ``[predictor, mean error at each step, median at each step, within, blow-ups]``
    for the clean model, the corrupted ones with and without α, and the baselines."""
    clean = results["clean"].summary()
    rows = []
    named = [("model, clean frames", clean["model"])]
    for cond in SKILL_CONDITIONS[1:]:
        if cond in results:
            named.append((f"model, {cond}", results[cond].summary()["model"]))
    named += [(b, clean[b]) for b in BASELINES]
    for name, s in named:
        H = len(s["mean"])
        st = [k for k in steps if k <= H]
        rows.append([name, " / ".join(f"{s['mean'][k - 1]:.3f}" for k in st),
                     " / ".join(f"{s['median'][k - 1]:.3f}" for k in st),
                     f"{s['within_all']:.0%}", s["blow_ups"]])
    return rows


def record_skill(results: dict, run_dir, order: int = 12) -> dict:
    """Draw the per-step state error (model under each condition and the baselines, with CIs)
    into ``RUN_DIR/figures/skill.png`` and write the ``skill`` report section."""
    run_dir = Path(run_dir)
    clean = results["clean"]
    c = clean.config
    steps = np.arange(1, c.horizon + 1)
    curves = {}
    for cond, r in results.items():
        s = r.summary()["model"]
        curves[f"model, {cond}"] = (np.array(s["mean"]), np.array(s["mean_low"]), np.array(s["mean_high"]))
    cs = clean.summary()
    for b in BASELINES:
        curves[b] = (np.array(cs[b]["mean"]), np.array(cs[b]["mean_low"]), np.array(cs[b]["mean_high"]))
    plots.plot_mse_curves(steps, curves, run_dir / "figures" / "skill.png",
                          title=f"State error of predicted frames over {clean.state_error['model'].shape[0]} episodes",
                          ylabel=f"{clean.label} error read by the state probe ({clean.unit})",
                          level=c.level)
    pick = [k for k in (1, 5, 10, 20) if k <= c.horizon]
    text = (f"{c.n_init} initial frames filtered, {c.horizon} steps predicted with the logged controls and "
            f"decoded; the state of every predicted frame is read by a nearest-neighbour probe fitted on the "
            f"training frames and their logged /state, and compared with the true state. Errors at steps "
            f"{', '.join(map(str, pick))}; 'within' is the share of predicted frames within "
            f"{clean.tolerance} {clean.unit} over all steps; a blow-up is a sequence with a predicted frame whose pixel "
            f"MSE exceeds {BLOW_UP_FACTOR:g}x the all-black frame's. Skill against the best trivial baseline "
            f"(black, mean or last frame; 1 is perfect, <= 0 no skill) at those steps: "
            + " / ".join(f"{cs['skill'][k - 1]:.2f}" for k in pick) + ".")
    data = {cond: r.summary() for cond, r in results.items()}
    tables = [{"caption": f"State error ({clean.unit}) at steps {' / '.join(map(str, pick))}, "
                          f"mean and median over episodes",
               "columns": ["predictor", "mean", "median", "within tolerance", "blow-ups"],
               "rows": skill_rows(results, pick)}]
    for name, (unit, tol, errs) in clean.coordinates.items():
        tables.append({
            "caption": f"{name.replace('_', ' ')} error ({unit}) at steps "
                       f"{' / '.join(map(str, pick))}, mean over episodes, clean frames",
            "columns": ["predictor", "mean", f"within {tol:g} {unit}"],
            "rows": [[p, " / ".join(f"{e[:, k - 1].mean():.3f}" for k in pick),
                      f"{(e <= tol).mean():.0%}"] for p, e in errs.items()]})
    return write_section(
        run_dir, "skill", "Predictive skill on the state, against trivial baselines", order=order, text=text,
        tables=tables,
        figures=[{"path": "figures/skill.png", "caption": "Per-step state error with 95% bootstrap bands"}],
        data=data)


def skill_headline_rows(summaries: dict, steps: Sequence[int] = (5, 10, 20)) -> list:
    """Rows ``[measure, value, CI]`` for a headline table from condition ->
    :meth:`SkillResult.summary`: the state error of the clean prediction and of each baseline at
    ``steps``, the share within tolerance, the skill score, blow-ups, and the corrupted
    predictions with and without α on the state."""
    results = summaries
    clean = summaries["clean"]
    what, unit = clean["label"], clean["unit"]
    H = len(clean["model"]["mean"])
    st = sorted({k for k in steps if k <= H} | {H})  # the last predicted step always (UR10: 9)
    fmt = lambda s, key: " / ".join(f"{s[key][k - 1]:.3f}" for k in st)  # noqa: E731
    ci = lambda s: " / ".join(f"[{s['mean_low'][k - 1]:.3f}, {s['mean_high'][k - 1]:.3f}]" for k in st)  # noqa: E731
    at = "/".join(map(str, st))
    rows = [[f"{what} error at step {at} ({unit}), clean, model: mean", fmt(clean["model"], "mean"), ci(clean["model"])],
            [f"{what} error at step {at}, clean, model: median", fmt(clean["model"], "median"), ""]]
    rows += [[f"{what} error at step {at}, baseline {b}: mean", fmt(clean[b], "mean"), ci(clean[b])]
             for b in BASELINES]
    rows.append([f"predicted frames within {clean['tolerance']} {unit} (steps 1-{H}), clean, model / "
                 "last frame / reconstruction",
                 f"{clean['model']['within_all']:.0%} / {clean['last frame']['within_all']:.0%} / "
                 f"{clean['reconstruction']['within_all']:.0%}", ""])
    rows.append([f"skill vs best trivial baseline at step {at}", " / ".join(f"{clean['skill'][k - 1]:.2f}" for k in st), ""])
    rows.append(["blow-ups (sequences), clean", clean["model"]["blow_ups"], ""])
    for cond in SKILL_CONDITIONS[1:]:
        if cond in results:
            s = results[cond]["model"]
            rows.append([f"{what} error at step {at}, {cond}: mean", fmt(s, "mean"), ci(s)])
            rows.append([f"blow-ups, {cond}", s["blow_ups"], ""])
    return rows
