"""Latent structure (section IV-A): smoothed latents with their ground truth, predicted latents,
and measurements with the covariances ``R / α`` the filter uses; its figures and report section.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from lgssm_ppl import plots
from lgssm_ppl.evaluation.episodes import batches, clean_frames, corrupt_frames, frames_tensor
from lgssm_ppl.evaluation.prediction import initialised_prediction
from lgssm_ppl.filtering import smooth_sequential
from lgssm_ppl.report import write_section
from lgssm_ppl.tasks.base import logged_coordinates

__all__ = ["LatentStructure", "latent_structure", "record_latent_structure"]


@dataclass
class LatentStructure:
    """Data for the latent-space figures (section IV-A).

    Attributes:
        z_smooth: ``(M, Dz)`` RTS-smoothed latent means ``E[z_k | a_{1:T}]`` of every frame.
        states_smooth: ``(M, Ds)`` their ground truth (angle, angular velocity, ...).
        z_pred: initialisation -> ``(M', Dz)`` predicted latent means: clean, and two of the
            initial frames obstructed without / with α.
        states_pred: ``(M', Ds)`` ground truth of the predicted frames.
        measurements: condition (clean / obstructed / noisy) -> ``(a_means (F, Da),
            covs (F, Da, Da))`` with ``cov = R / α_k`` (eq. 12).
        state_names: names of the ground-truth entries.
        state_units: their units (``Coordinate.unit``).
        state_periodic: whether each is an angle on the circle (``Coordinate.periodic``).
    """

    z_smooth: np.ndarray
    states_smooth: np.ndarray
    z_pred: dict
    states_pred: np.ndarray
    measurements: dict
    state_names: tuple
    state_units: tuple
    state_periodic: tuple


def latent_structure(model, L_train: float, episodes: Sequence, n_init: int = 4, horizon: int = 20,
                     n_obstructed: int = 2, max_frames: int = 40, seed: int = 0, batch_size: int = 16,
                     options: dict | None = None, progress: bool = True) -> LatentStructure:
    """Smoothed latents, predicted latents under obstructed initialisations, and measurements.

    * Smoothing: each clean episode is filtered with α = 1 and smoothed with the RTS equations
      (Särkkä Thm. 8.2) using the matrices the filter chose.
    * Prediction (fig. 4): ``n_obstructed`` of the ``n_init`` initial frames, chosen at random
      per episode, get an obstruction; the latent mean is rolled out ``horizon`` steps.
    * Measurements (fig. 3): up to ``max_frames`` frames, clean, obstructed and noisy, each
      encoded to ``a_k`` with covariance ``R_k = R / α_k`` (eq. 12).

    ``options`` are extra :class:`~lgssm_ppl.tasks.corruptions.Corruption` settings (e.g. the
    obstruction size for small frames).
    """
    from tqdm import tqdm

    if not 0 <= n_obstructed <= n_init:
        raise ValueError(f"n_obstructed must be in [0, n_init={n_init}], got {n_obstructed}")
    T = min(ep.n_frames for ep in episodes)
    horizon = min(horizon, T - n_init)
    if horizon < 1:
        raise ValueError(f"episodes of {T} frames leave nothing to predict after {n_init} initial frames")
    rng = np.random.default_rng(seed)
    clean = np.stack([clean_frames(ep)[:T] for ep in episodes])
    u_all = torch.from_numpy(np.stack([ep.actions[: T - 1] for ep in episodes]).astype(np.float32))
    states = np.stack([ep.states[:T] for ep in episodes])
    obstructed = np.stack([corrupt_frames(x[:n_init], {int(k): "obstruction" for k in
                                                       rng.choice(n_init, n_obstructed, replace=False)}, rng,
                                           options)
                           for x in clean])
    z_s, z_pred = [], {"clean initialisation": [], "obstructed, without α": [], "obstructed, with α": []}
    model.eval()
    with torch.no_grad():
        for idx in tqdm(batches(len(episodes), batch_size), desc="latents", unit="batch",
                        disable=not progress):
            idx = list(idx)
            x, u = frames_tensor(clean[idx]), u_all[idx]
            a, _ = model.encode(x)
            post = model.filter(a, u)
            z_s.append(smooth_sequential(model.dynamics, post, u).means.numpy())
            u_init, u_fut = u[:, : n_init - 1], u[:, n_init - 1 : n_init - 1 + horizon]
            for label, frames, use_alpha in (("clean initialisation", clean[idx, :n_init], False),
                                             ("obstructed, without α", obstructed[idx], False),
                                             ("obstructed, with α", obstructed[idx], True)):
                _, _, pred = initialised_prediction(model, L_train, frames_tensor(frames), u_init, u_fut, use_alpha)
                z_pred[label].append(pred.z_means.numpy())
        # measurements of single frames: clean, obstructed, noisy versions of the same frames
        picks = [(int(i), int(k)) for i, k in zip(rng.integers(0, len(episodes), max_frames),
                                                  rng.integers(0, T, max_frames))]
        base = np.stack([clean[i, k] for i, k in picks])  # (F, H, W)
        R = model.dynamics.R.detach().double().numpy()
        measurements = {}
        for label, kind in (("clean", None), ("obstructed", "obstruction"), ("noisy", "noise")):
            frames = base if kind is None else corrupt_frames(base, {j: kind for j in range(len(base))}, rng,
                                                              options)
            x = frames_tensor(frames[:, None])  # (F, 1, 1, H, W): F sequences of one frame
            a, _ = model.encode(x)
            alpha = model.alpha(x, L_train)[:, 0].double().numpy()
            # eq. 12: R_k = R / α_k
            measurements[label] = (a[:, 0].double().numpy(), R[None] / alpha[:, None, None])
    n_states = states.shape[-1]
    coordinates = logged_coordinates(episodes[0].metadata)
    return LatentStructure(
        z_smooth=np.concatenate(z_s).reshape(-1, model.config.z_dim),
        states_smooth=states.reshape(-1, n_states),
        z_pred={k: np.concatenate(v).reshape(-1, model.config.z_dim) for k, v in z_pred.items()},
        states_pred=states[:, n_init : n_init + horizon].reshape(-1, n_states),
        measurements=measurements,
        state_names=tuple(c.name for c in coordinates),
        state_units=tuple(c.unit for c in coordinates),
        state_periodic=tuple(c.periodic for c in coordinates),
    )


def record_latent_structure(ls: LatentStructure, run_dir, order: int = 20):
    """Draw the three latent figures and write the ``latent`` report section."""
    run_dir = Path(run_dir)
    names = [n.replace("_", " ") for n in ls.state_names]
    labels = [f"{n} ({u})" for n, u in zip(names, ls.state_units)]
    colours = {label: ls.states_smooth[:, i] for i, label in enumerate(labels)}
    plots.plot_latent_space(ls.z_smooth, colours, run_dir / "figures" / "latent_space.png",
                            title="RTS-smoothed latent means of clean episodes",
                            cyclic=[label for label, p in zip(labels, ls.state_periodic) if p])
    first = ls.states_pred[:, 0]
    plots.plot_predicted_latents({k: (v, first) for k, v in ls.z_pred.items()},
                                 run_dir / "figures" / "predicted_latents.png",
                                 title=f"Predicted latents, coloured by ground-truth {names[0]}",
                                 colour_label=f"ground-truth {names[0]} ({ls.state_units[0]})",
                                 periodic=ls.state_periodic[0])
    plots.plot_measurements(ls.measurements, run_dir / "figures" / "measurements.png")
    rows = [[k, float(np.mean(np.trace(cov, axis1=1, axis2=2))), float(np.median(np.trace(cov, axis1=1, axis2=2)))]
            for k, (_, cov) in ls.measurements.items()]
    return write_section(
        run_dir, "latent", "Latent structure (IV-A)", order=order,
        text="Smoothed latent space coloured by the ground truth, latents predicted from clean and "
             "obstructed initialisations, and measurements with their covariances R/α.",
        tables=[{"caption": "Measurement covariance size tr(R/α)", "columns": ["frames", "mean", "median"],
                 "rows": rows}],
        figures=[{"path": "figures/latent_space.png", "caption": "Smoothed latent space (cf. fig. 2)"},
                 {"path": "figures/predicted_latents.png", "caption": "Predicted latents (cf. fig. 4)"},
                 {"path": "figures/measurements.png", "caption": "Measurements and covariances (cf. fig. 3)"}],
        data={"points": int(len(ls.z_smooth))})
