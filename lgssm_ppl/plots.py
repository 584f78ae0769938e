"""The figures of section IV, drawn with matplotlib's Agg backend from plain numpy arrays.

Every function takes arrays (no model, no files), writes one PNG atomically and returns its path,
so the same figure can be drawn from a live experiment or from a results file.
"""
from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Ellipse, Rectangle  # noqa: E402

from lgssm_ppl._atomic import atomic_write  # noqa: E402

__all__ = [
    "plot_prediction_strip",
    "plot_mse_curves",
    "plot_latent_space",
    "plot_predicted_latents",
    "plot_measurements",
    "plot_alpha_histograms",
    "plot_tracking_costs",
    "plot_training_curves",
    "plot_balance",
]

# The paper's colours: with α red, without α blue (fig. 6).
WITH_COLOUR, WITHOUT_COLOUR, CLEAN_COLOUR = "tab:red", "tab:blue", "tab:green"
_DPI = 110


def _save(fig, path) -> Path:
    """Write ``fig`` as PNG to ``path`` via a temp file + ``os.replace`` and close it."""
    try:
        return atomic_write(path, lambda f: fig.savefig(f, dpi=_DPI, format="png", bbox_inches="tight"))
    finally:
        plt.close(fig)


def _frames(name: str, x) -> np.ndarray:
    """``x`` as float ``(T, H, W)`` in [0, 1]; accepts ``(T, 1, H, W)`` and uint8."""
    x = np.asarray(x)
    if x.ndim == 4 and x.shape[1] == 1:
        x = x[:, 0]
    if x.ndim != 3:
        raise ValueError(f"{name} must be frames (T, H, W) or (T, 1, H, W), got shape {x.shape}")
    return x.astype(np.float64) / 255.0 if x.dtype == np.uint8 else x.astype(np.float64)


def plot_prediction_strip(
    ground_truth,
    rows: Mapping[str, np.ndarray],
    n_init: int,
    path,
    corrupted: Sequence[int] = (),
    title: str = "",
    first_step: int = 1,
) -> Path:
    """The prediction figure (fig. 5): ground truth on top, one row per model below.

    Args:
        ground_truth: ``(T, H, W)`` frames; the first ``n_init`` are the (corrupted) inputs.
        rows: label -> ``(T, H, W)``: filtered reconstructions for the first ``n_init`` columns,
            then the predictions (e.g. ``{"with α": ..., "without α": ...}``).
        n_init: number of initialisation frames, framed in red as in the paper.
        path: output PNG.
        corrupted: 0-based indices of corrupted input frames (marked "noise"/"obstructed" by the
            caller through ``title``; here underlined in orange).
        first_step: the time-step number printed above column 0.
    """
    gt = _frames("ground_truth", ground_truth)
    named = [("ground truth", gt)] + [(k, _frames(k, v)) for k, v in rows.items()]
    T = gt.shape[0]
    for k, v in named:
        if v.shape != gt.shape:
            raise ValueError(f"row {k!r} has shape {v.shape}, ground truth {gt.shape}")
    fig, axes = plt.subplots(len(named), T, figsize=(0.62 * T + 1.2, 0.7 * len(named) + 0.6),
                             squeeze=False, gridspec_kw=dict(wspace=0.04, hspace=0.06))
    for r, (label, frames) in enumerate(named):
        for c in range(T):
            ax = axes[r, c]
            ax.imshow(frames[c], cmap="gray", vmin=0.0, vmax=1.0, interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(str(first_step + c), fontsize=7, pad=2)
            if c < n_init:
                for side in ax.spines.values():
                    side.set_edgecolor("red")
                    side.set_linewidth(1.6)
            if r == 0 and c in corrupted:
                ax.add_patch(Rectangle((0, 0), 1, 0.06, transform=ax.transAxes, color="orange",
                                       clip_on=False))
        axes[r, 0].set_ylabel(label, rotation=0, ha="right", va="center", fontsize=8)
    fig.suptitle(title or f"Prediction from {n_init} initial frames (red frames)", fontsize=9, y=1.0)
    return _save(fig, path)


def plot_mse_curves(
    steps,
    curves: Mapping[str, tuple],
    path,
    title: str = "Per-step prediction MSE",
    ylabel: str = "image MSE (per pixel)",
    level: float = 0.95,
) -> Path:
    """Mean per-step MSE with confidence bands.

    Args:
        steps: ``(H,)`` step indices (x axis).
        curves: label -> ``(mean, low, high)`` arrays ``(H,)`` (a :class:`~lgssm_ppl.metrics.ConfidenceInterval`).
        path: output PNG.
        level: the confidence level, for the legend.
    """
    steps = np.asarray(steps)
    colours = {"with": WITH_COLOUR, "without": WITHOUT_COLOUR, "clean": CLEAN_COLOUR}
    fig, ax = plt.subplots(figsize=(6.0, 3.6))
    for i, (label, (mean, low, high)) in enumerate(curves.items()):
        key = next((k for k in ("clean", "without", "with") if k in label.lower()), None)
        colour = colours.get(key, f"C{i + 3}")
        ax.plot(steps, mean, color=colour, label=label, marker="o", ms=3, lw=1.5)
        ax.fill_between(steps, low, high, color=colour, alpha=0.2, lw=0)
    ax.set_xlabel("prediction step (frames after the initial window)")
    ax.set_ylabel(ylabel)
    ax.set_title(f"{title}\n(bands: {level:.0%} confidence interval of the mean over episodes)", fontsize=9)
    ax.set_ylim(bottom=0.0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def _to3(z: np.ndarray) -> tuple[np.ndarray, str]:
    """Points ``(N, Dz)`` as at most 3 coordinates: as they are, or their top-3 PCA scores."""
    z = np.asarray(z, dtype=np.float64)
    if z.ndim != 2:
        raise ValueError(f"latent points must be (N, Dz), got shape {z.shape}")
    if z.shape[1] <= 3:
        return z, "z"
    centred = z - z.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    return centred @ vt[:3].T, "PC"


def _scatter(ax, pts, colour, cmap, vmin, vmax, s=6):
    if pts.shape[1] >= 3:
        return ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], c=colour, cmap=cmap, vmin=vmin,
                          vmax=vmax, s=s, depthshade=False)
    y = pts[:, 1] if pts.shape[1] > 1 else np.zeros(len(pts))
    return ax.scatter(pts[:, 0], y, c=colour, cmap=cmap, vmin=vmin, vmax=vmax, s=s)


def _axes(fig, n_cols: int, dims: int, index: int, prefix: str):
    ax = fig.add_subplot(1, n_cols, index, projection="3d" if dims >= 3 else None)
    ax.set_xlabel(f"{prefix}$_1$")
    ax.set_ylabel(f"{prefix}$_2$")
    if dims >= 3:
        ax.set_zlabel(f"{prefix}$_3$")
    return ax


def plot_latent_space(z, colours: Mapping[str, np.ndarray], path,
                      title: str = "Smoothed latent space", cyclic: Sequence[str] = ()) -> Path:
    """Latent points coloured by ground-truth quantities (fig. 2: angle left, velocity right).

    Args:
        z: ``(N, Dz)`` smoothed latent means (Dz > 3: the top 3 principal components are shown).
        colours: label -> ``(N,)`` values, one panel each.
        cyclic: the labels whose values are angles on the circle, in [-pi, pi): a cyclic colour
            map over that range.
        path: output PNG.
    """
    pts, prefix = _to3(z)
    fig = plt.figure(figsize=(5.0 * len(colours), 4.4))
    for i, (label, values) in enumerate(colours.items(), start=1):
        values = np.asarray(values, dtype=np.float64)
        if values.shape != (pts.shape[0],):
            raise ValueError(f"colour {label!r} has shape {values.shape}, expected ({pts.shape[0]},)")
        ax = _axes(fig, len(colours), pts.shape[1], i, prefix)
        cyclic_ = label in set(cyclic)
        sc = _scatter(ax, pts, values, "twilight" if cyclic_ else "coolwarm",
                      -np.pi if cyclic_ else None, np.pi if cyclic_ else None)
        fig.colorbar(sc, ax=ax, shrink=0.65, pad=0.2 if pts.shape[1] >= 3 else 0.04, label=label)
        ax.set_title(f"coloured by {label}", fontsize=9)
    fig.suptitle(f"{title} ({pts.shape[0]} points)", fontsize=10)
    return _save(fig, path)


def plot_predicted_latents(panels: Mapping[str, tuple], path,
                           title: str = "Predicted latent states, coloured by ground-truth angle",
                           colour_label: str = "ground-truth angle (rad)",
                           periodic: bool = True) -> Path:
    """Predicted latents under different initialisations (fig. 4), on shared axes.

    Args:
        panels: label -> ``(z (N, Dz), value (N,))``, e.g. clean / obstructed without α /
            obstructed with α, coloured by a ground-truth coordinate's value.
        path: output PNG.
        colour_label: the colour bar's label (the coordinate and its unit).
        periodic: the coordinate is an angle in [-pi, pi) (a cyclic colour map over that
            range); otherwise the colours span the values.
    """
    stacked = np.concatenate([np.asarray(z) for z, _ in panels.values()])
    pts_all, prefix = _to3(stacked)
    lo, hi = pts_all.min(axis=0), pts_all.max(axis=0)
    pad = 0.05 * (hi - lo + 1e-9)
    fig = plt.figure(figsize=(4.9 * len(panels) + 1.2, 4.4))
    start, sc = 0, None
    values = np.concatenate([np.asarray(v, dtype=float) for _, v in panels.values()])
    cmap, vmin, vmax = (("twilight", -np.pi, np.pi) if periodic else
                        ("viridis", float(values.min()), float(values.max())))
    for i, (label, (z, angle)) in enumerate(panels.items(), start=1):
        n = len(z)
        pts = pts_all[start : start + n]
        start += n
        ax = _axes(fig, len(panels), pts.shape[1], i, prefix)
        sc = _scatter(ax, pts, np.asarray(angle), cmap, vmin, vmax)
        ax.set_xlim(lo[0] - pad[0], hi[0] + pad[0])
        if pts.shape[1] > 1:
            ax.set_ylim(lo[1] - pad[1], hi[1] + pad[1])
        if pts.shape[1] > 2:
            ax.set_zlim(lo[2] - pad[2], hi[2] + pad[2])
        ax.set_title(label, fontsize=9)
    fig.colorbar(sc, ax=fig.axes, shrink=0.6, pad=0.06, label=colour_label)
    fig.suptitle(title, fontsize=10)
    return _save(fig, path)


_MARKERS = {"clean": ("o", True), "obstruct": ("s", False), "nois": ("^", False), "drop": ("D", False)}


def plot_measurements(groups: Mapping[str, tuple], path, n_std: float = 2.0,
                      title: str = "Measurements $a_k$ with covariances $R_k = R/\\alpha_k$") -> Path:
    """Measurement means with covariance ellipses (fig. 3).

    Args:
        groups: label -> ``(means (N, Da), covs (N, Da, Da))``; the first two coordinates are drawn.
        path: output PNG.
        n_std: ellipse radius in standard deviations.
    """
    fig, ax = plt.subplots(figsize=(5.6, 5.0))
    for i, (label, (means, covs)) in enumerate(groups.items()):
        means, covs = np.asarray(means, dtype=np.float64), np.asarray(covs, dtype=np.float64)
        if means.ndim != 2 or covs.shape != (*means.shape, means.shape[1]):
            raise ValueError(f"group {label!r}: means (N, Da) and covs (N, Da, Da) expected, "
                             f"got {means.shape} and {covs.shape}")
        marker, filled = next((v for k, v in _MARKERS.items() if k in label.lower()), ("o", True))
        colour = f"C{i}"
        ax.scatter(means[:, 0], means[:, 1], marker=marker, s=28, label=label,
                   facecolors=colour if filled else "none", edgecolors=colour, zorder=3)
        for m, c in zip(means, covs[:, :2, :2]):
            vals, vecs = np.linalg.eigh(c)
            angle = np.degrees(np.arctan2(vecs[1, 1], vecs[0, 1]))
            w, h = 2.0 * n_std * np.sqrt(np.maximum(vals[::-1], 0.0))
            ax.add_patch(Ellipse(m, w, h, angle=angle, fill=False, edgecolor="red", lw=0.8,
                                 alpha=0.7, zorder=2))
    ax.autoscale_view()
    ax.set_xlabel("$a_1$")
    ax.set_ylabel("$a_2$")
    ax.set_title(f"{title}\n(red: {n_std:g}-sigma ellipses)", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def plot_alpha_histograms(alphas: Mapping[str, np.ndarray], path, aucs: Mapping[str, float] | None = None,
                          title: str = "Novelty score α per frame condition") -> Path:
    """Histograms of α for clean and corrupted frames, with each corruption's ROC AUC.

    Args:
        alphas: label -> ``(N,)`` α values (e.g. clean, noise, obstruction, drop).
        aucs: label -> AUC of α separating clean from that label, shown in the legend.
        path: output PNG.
    """
    values = {k: np.asarray(v, dtype=np.float64).ravel() for k, v in alphas.items()}
    pooled = np.concatenate(list(values.values()))
    positive = pooled[pooled > 0]
    lo = max(positive.min(), 1e-4) if positive.size else 1e-4
    bins = np.geomspace(lo, max(pooled.max(), lo * 10), 40)
    fig, ax = plt.subplots(figsize=(6.0, 3.6))
    for label, v in values.items():
        text = label if not aucs or label not in aucs else f"{label} (AUC {aucs[label]:.3f})"
        ax.hist(np.clip(v, lo, None), bins=bins, alpha=0.5, label=text)
    ax.set_xscale("log")
    ax.set_xlabel("α (log scale; larger = more trusted)")
    ax.set_ylabel("frames")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    return _save(fig, path)


def plot_tracking_costs(costs: Mapping[tuple, Sequence[float]], path,
                        title: str = "Tracking cost $\\sum_k \\|q_{goal} - q_k\\|^2$") -> Path:
    """Box plots of tracking costs per trial and occlusion class, with vs without α (fig. 6).

    Args:
        costs: ``(trial, occlusion_class, with_alpha: bool)`` -> costs of the repeats.
        path: output PNG.

    One panel per trial for up to six (the UR10's start configurations, as fig. 6); more trials
    (random starts, e.g. ``pendulum_balance``) are pooled into one panel. The cost axis is
    logarithmic where the costs span more than two decades (a fall costs ~100x a balanced run).
    """
    if len({k[0] for k in costs}) > 6:
        n = len({k[0] for k in costs})
        pooled: dict = {}
        for (_, cls, flag), vs in costs.items():
            pooled.setdefault((f"all {n} trials", cls, flag), []).extend(vs)
        costs = pooled
    values = np.array([v for vs in costs.values() for v in vs], float)
    log_axis = values.size > 0 and values.min() > 0 and values.max() / values.min() > 100
    trials = sorted({k[0] for k in costs}, key=str)
    classes = sorted({k[1] for k in costs}, key=str)
    cols = min(3, len(trials))
    rows = -(-len(trials) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(max(4.2, 0.9 * len(classes) + 1.6) * cols, 3.4 * rows),
                             squeeze=False)
    for ax, trial in zip(axes.ravel(), trials):
        for j, cls in enumerate(classes):
            for offset, with_alpha, colour in ((-0.18, True, WITH_COLOUR), (0.18, False, WITHOUT_COLOUR)):
                data = costs.get((trial, cls, with_alpha))
                if data is None or len(data) == 0:
                    continue
                ax.boxplot([list(data)], positions=[j + offset], widths=0.3, patch_artist=True,
                           boxprops=dict(facecolor=colour, alpha=0.45, edgecolor=colour),
                           medianprops=dict(color="black"), whiskerprops=dict(color=colour),
                           capprops=dict(color=colour), flierprops=dict(markeredgecolor=colour))
        ax.set_xticks(range(len(classes)))
        ax.set_xticklabels([str(c) for c in classes], fontsize=7, rotation=20)
        ax.set_xlim(-0.6, len(classes) - 0.4)
        ax.set_title(trial if isinstance(trial, str) else f"trial {trial}", fontsize=9)
        ax.set_xlabel("occlusion class")
        ax.set_ylabel("tracking cost" + (" (log scale)" if log_axis else ""))
        if log_axis:
            ax.set_yscale("log")
        ax.grid(alpha=0.3, axis="y")
    for ax in axes.ravel()[len(trials):]:
        ax.set_visible(False)
    handles = [Rectangle((0, 0), 1, 1, facecolor=c, alpha=0.45) for c in (WITH_COLOUR, WITHOUT_COLOUR)]
    fig.legend(handles, ["With α", "Without α"], loc="upper right", fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def plot_training_curves(records: Sequence[Mapping], path, warmup: int = 0) -> Path:
    """Training curves (a run's ``metrics.jsonl`` records): three panels against the optimiser step: -ELBO, reconstruction term and KL term, each
    for training (every ``log_every`` steps) and validation (every ``eval_every``)."""
    panels = (("loss", "negative ELBO per sequence"), ("recon", "reconstruction  -log p(x | a)"),
              ("kl", "KL  log q(a | x) - log p(a | u)"))
    fig, axes = plt.subplots(1, len(panels), figsize=(14, 4))
    last = max((r["step"] for r in records), default=0)
    for ax, (key, title) in zip(axes, panels):
        values = []
        for split, style in (("train", "-"), ("val", "o-")):
            pts = [(r["step"], r[key]) for r in records if r.get("split") == split and key in r]
            if pts:
                ax.plot(*zip(*pts), style, label=split, lw=1, ms=3)
                values += [v for _, v in pts]
        if len(values) > 10:
            # The first steps' values dwarf the rest; keep the axis on where training goes.
            lo, hi = np.min(values), np.quantile(values, 0.95)
            pad = 0.05 * (hi - lo) or 1.0
            ax.set_ylim(lo - pad, hi + pad)
        if 0 < warmup <= last:
            ax.axvline(warmup, color="grey", ls=":", lw=1, label="dynamics network joins")
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("optimiser step")
        ax.set_ylabel("nats per sequence")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    # redrawn every minute while training: no fsync
    try:
        return atomic_write(path, lambda f: fig.savefig(f, dpi=100, format="png"), fsync=False)
    finally:
        plt.close(fig)


def plot_balance(angles: Sequence[np.ndarray], period: float, path, lead_in: int = 0,
                 title: str = "pendulum balance", angle: str = "angle") -> Path:
    """Angle off upright against time for every balance episode (``angles``: one ``(T,)`` array
    of wrapped angles per episode, ``angle`` their coordinate's name), episodes that fell
    (|theta| > pi/2 after the lead-in) in red, with the pi/6 (PC3's measure) and 8 degree
    (dm-control's reward) bands."""
    fig, ax = plt.subplots(figsize=(7, 3.6))
    fell = 0
    for th in angles:
        th = np.asarray(th, dtype=float)
        down = bool((np.abs(th[lead_in:]) > np.pi / 2).any())
        th = np.unwrap(th)  # a pole that swings round leaves the axes instead of jumping
        fell += down
        t = np.arange(th.size) * period
        ax.plot(t, th, color="tab:red" if down else "tab:blue", alpha=0.35 if down else 0.8, lw=1)
    for bound, label, colour in ((np.pi / 6, "±π/6", "0.85"), (np.radians(8), "±8°", "0.7")):
        ax.axhspan(-bound, bound, color=colour, zorder=0, label=label)
    if lead_in:
        ax.axvline(lead_in * period, color="k", ls=":", lw=1, label="first plan")
    ax.set_ylim(-np.pi, np.pi)
    ax.set_xlabel("time (s)")
    ax.set_ylabel(f"{angle.replace('_', ' ')} off upright (rad)")
    ax.set_title(f"{title}: {len(angles) - fell} of {len(angles)} held (blue), {fell} fell (red)")
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


def plot_swingup(angles: Sequence[np.ndarray], period: float, path,
                 returns: Sequence[float] | None = None, return_max: int | None = None,
                 title: str = "pendulum swing-up", angle: str = "angle") -> Path:
    """Distance from upright ``|theta|`` (0 upright, pi hanging; ``angle`` the coordinate's
    name) against time for every swing-up episode, with the 8 degree band of dm-control's
    reward and pi/6; the title gives the mean return (of at most ``return_max``) when
    ``returns`` are known."""
    fig, ax = plt.subplots(figsize=(7, 3.6))
    for th in angles:
        th = np.abs(np.asarray(th, dtype=float))
        ax.plot(np.arange(th.size) * period, th, color="tab:blue", alpha=0.5, lw=1)
    for bound, label, colour in ((np.pi / 6, "π/6", "0.85"), (np.radians(8), "8°", "0.7")):
        ax.axhspan(0, bound, color=colour, zorder=0, label=label)
    ax.set_ylim(0, np.pi)
    ax.set_xlabel("time (s)")
    ax.set_ylabel(f"|{angle.replace('_', ' ')}| off upright (rad)")
    head = f"{title}: {len(angles)} episodes"
    if returns is not None and len(returns):
        head += (f", return mean {np.mean(returns):.1f}"
                 + (f" of at most {return_max}" if return_max else ""))
    ax.set_title(head)
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    return _save(fig, path)
