"""Section IV's experiments, computed from logged episodes and a trained model.

* Prediction (IV-A1 / IV-B1): filter ``n_init`` initial frames, some corrupted, roll the latent
  state out ``horizon`` steps with the logged controls, decode, and compare with the logged
  ground-truth frames; per-step image MSE with α, without α, and from a clean initialisation.
* Latent structure (IV-A): RTS-smoothed latents with their ground-truth states, predicted
  latents from clean and obstructed initialisations, and measurement means with the
  covariances ``R_k = R / α_k`` the filter uses (eq. 12).
* OOD detection: the ROC AUC of α separating clean frames from noisy, obstructed and dropped
  ones, per corruption type.
* Control (IV-B): tracking costs of closed-loop control logs, per trial, occlusion class and
  with/without α.

Statistics helpers (:func:`roc_auc`, :func:`mean_ci`) are pure numpy/scipy.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import NamedTuple, Sequence

import numpy as np
from scipy import stats as _sps

__all__ = [
    "ConfidenceInterval",
    "roc_auc",
    "mean_ci",
    "PredictionConfig",
    "PredictionResult",
    "CONDITIONS",
    "load_episodes",
    "corrupt_frames",
    "run_prediction_experiment",
    "LatentStructure",
    "latent_structure",
    "OODResult",
    "ood_detection",
    "control_costs",
    "record_prediction",
    "record_latent_structure",
    "record_ood",
    "record_control",
]


class ConfidenceInterval(NamedTuple):
    """A sample mean with a two-sided confidence interval ``[low, high]``; arrays share a shape."""

    mean: np.ndarray
    low: np.ndarray
    high: np.ndarray


def roc_auc(positive, negative) -> float:
    """Area under the ROC curve of a score that should be larger for ``positive`` samples.

    ``AUC = P(s⁺ > s⁻) + ½ P(s⁺ = s⁻)`` over independent draws, computed from the Mann–Whitney
    statistic ``U = R⁺ − n⁺(n⁺ + 1)/2`` with ``R⁺`` the sum of the positives' mid-ranks in the
    pooled sample, so ties count one half; ``AUC = U / (n⁺ n⁻)``. O(n log n).

    Args:
        positive: scores of the positive class, any shape (flattened), finite.
        negative: scores of the negative class, any shape (flattened), finite.

    Returns:
        AUC in [0, 1]; 1 means every positive outscores every negative.
    """
    pos = np.asarray(positive, dtype=np.float64).ravel()
    neg = np.asarray(negative, dtype=np.float64).ravel()
    for name, v in (("positive", pos), ("negative", neg)):
        if v.size == 0:
            raise ValueError(f"roc_auc needs at least one {name} score, got none")
        if not np.all(np.isfinite(v)):
            raise ValueError(f"roc_auc got {int((~np.isfinite(v)).sum())} non-finite {name} scores")
    ranks = _sps.rankdata(np.concatenate([pos, neg]))  # mid-ranks: ties share their mean rank
    u = ranks[: pos.size].sum() - pos.size * (pos.size + 1) / 2.0
    return float(u / (pos.size * neg.size))


def mean_ci(
    samples,
    level: float = 0.95,
    method: str = "t",
    n_boot: int = 4000,
    seed: int = 0,
) -> ConfidenceInterval:
    """Mean over axis 0 with a two-sided confidence interval.

    ``method="t"``: Student-t interval ``x̄ ± t_{(1+level)/2, n-1} · s / √n`` with ``s`` the
    sample standard deviation (ddof 1). ``method="bootstrap"``: percentile bootstrap, the
    ``(1-level)/2`` and ``(1+level)/2`` quantiles of the means of ``n_boot`` resamples drawn
    with replacement (seeded, so reports are reproducible).

    Args:
        samples: ``(N, *shape)`` independent samples (e.g. episodes x prediction steps), N >= 2.
        level: confidence level in (0, 1).
        method: "t" or "bootstrap".
        n_boot: bootstrap resamples.
        seed: bootstrap seed.

    Returns:
        :class:`ConfidenceInterval` of arrays of shape ``shape``.
    """
    x = np.asarray(samples, dtype=np.float64)
    if x.ndim == 0 or x.shape[0] < 2:
        raise ValueError(f"mean_ci needs at least 2 samples along axis 0, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError("mean_ci got non-finite samples")
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    n = x.shape[0]
    mean = x.mean(axis=0)
    if method == "t":
        half = _sps.t.ppf(0.5 + level / 2.0, df=n - 1) * x.std(axis=0, ddof=1) / math.sqrt(n)
        return ConfidenceInterval(mean, mean - half, mean + half)
    if method == "bootstrap":
        rng = np.random.default_rng(seed)
        means = np.empty((n_boot, *x.shape[1:]))
        # chunks keep the (chunk, N, *shape) gather small for long per-step arrays
        for start in range(0, n_boot, 256):
            idx = rng.integers(0, n, size=(min(256, n_boot - start), n))
            means[start : start + idx.shape[0]] = x[idx].mean(axis=1)
        low, high = np.quantile(means, [0.5 - level / 2.0, 0.5 + level / 2.0], axis=0)
        return ConfidenceInterval(mean, low, high)
    raise ValueError(f"unknown confidence-interval method {method!r}; use 't' or 'bootstrap'")


# ---------------------------------------------------------------------------------- episodes


def load_episodes(paths: Sequence, progress: bool = True) -> list:
    """Read MCAP episode logs (:func:`lgssm_ppl.mcap_log.read_episode`) with a progress bar.

    Args:
        paths: files, or folders whose ``*.mcap`` files are read in name order.
    """
    from pathlib import Path

    from tqdm import tqdm

    from lgssm_ppl.mcap_log import read_episode

    files = []
    for p in map(Path, paths):
        if p.is_dir():
            found = sorted(p.glob("*.mcap"))
            if not found:
                raise FileNotFoundError(f"no *.mcap episode logs in {p}")
            files += found
        elif p.exists():
            files.append(p)
        else:
            raise FileNotFoundError(f"no episode log or folder {p}")
    return [read_episode(f) for f in tqdm(files, desc="read logs", unit="ep", disable=not progress)]


def _clean(ep) -> np.ndarray:
    """uint8 ``(T, H, W)``: the clean frames of an episode (what the camera really showed)."""
    return ep.images if ep.clean_images is None else ep.clean_images


def _frames_tensor(frames: np.ndarray):
    """uint8 ``(*b, T, H, W)`` -> float32 tensor ``(*b, T, 1, H, W)`` in [0, 1]."""
    import torch

    return torch.from_numpy(np.ascontiguousarray(frames)).float().div_(255.0).unsqueeze(-3)


def corrupt_frames(frames: np.ndarray, which: dict, rng: np.random.Generator,
                   options: dict | None = None) -> np.ndarray:
    """A copy of uint8 ``frames (T, H, W)`` with frame ``k`` corrupted by kind ``which[k]``.

    Args:
        frames: uint8 ``(T, H, W)``.
        which: 0-based frame index -> corruption kind (:data:`lgssm_ppl.tasks.corruptions.KINDS`).
        rng: source of the rectangles and noise.
        options: extra :class:`~lgssm_ppl.tasks.corruptions.Corruption` fields (e.g. ``noise_std``).
    """
    from lgssm_ppl.tasks.corruptions import Corruption

    out = frames.copy()
    for k, kind in sorted(which.items()):
        if not 0 <= k < frames.shape[0]:
            raise ValueError(f"cannot corrupt frame {k} of an episode of {frames.shape[0]} frames")
        # one occurrence of one frame starting at k is placed exactly at k
        plan = Corruption(kind=kind, N_o=1, D=1, first=k, **(options or {})).plan(
            k + 1, frames.shape[1:], rng)
        out[k] = plan.apply(k, frames[k])
    return out


# ------------------------------------------------------------------------------- prediction

CONDITIONS = ("corrupted, with α", "corrupted, without α", "clean, with α", "clean, without α")
"""Initialisations of the prediction experiment: (corrupted | clean frames) x (with | without α)."""


@dataclass(frozen=True)
class PredictionConfig:
    """Settings of the prediction experiment (section IV-A1).

    Attributes:
        n_init: initial frames filtered (4 in the paper).
        horizon: predicted frames (20 in the paper); episodes need ``n_init + horizon`` frames.
        corruptions: ``(frame, kind)`` pairs, frames numbered from 1 as in the paper's figure
            (default: noise on frame 2, an obstruction on frame 4).
        options: extra :class:`~lgssm_ppl.tasks.corruptions.Corruption` settings as
            ``(key, value)`` pairs, e.g. ``(("noise_std", 0.5), ("max_side", 23))``.
        level: confidence level of the intervals.
        ci: "t" or "bootstrap".
        seed: seed of the corruptions.
        batch_size: episodes per forward pass.
    """

    n_init: int = 4
    horizon: int = 20
    corruptions: tuple = ((2, "noise"), (4, "obstruction"))
    options: tuple = ()
    level: float = 0.95
    ci: str = "t"
    seed: int = 0
    batch_size: int = 16

    def __post_init__(self):
        from lgssm_ppl.tasks.corruptions import KINDS

        if self.n_init < 1 or self.horizon < 1:
            raise ValueError(f"need n_init >= 1 and horizon >= 1, got {self.n_init}, {self.horizon}")
        object.__setattr__(self, "corruptions", tuple((int(f), str(k)) for f, k in self.corruptions))
        object.__setattr__(self, "options", tuple(sorted(dict(self.options).items())))
        for frame, kind in self.corruptions:
            if not 1 <= frame <= self.n_init:
                raise ValueError(f"corrupted frame {frame} is not one of the initial frames 1..{self.n_init}")
            if kind not in KINDS:
                raise ValueError(f"unknown corruption kind {kind!r}; known: {', '.join(KINDS)}")
        if self.ci not in ("t", "bootstrap"):
            raise ValueError(f"ci must be 't' or 'bootstrap', got {self.ci!r}")

    @staticmethod
    def parse_corruptions(spec: str) -> tuple:
        """``"2=noise,4=obstruction"`` -> ``((2, "noise"), (4, "obstruction"))``; ``""`` -> none."""
        out = []
        for item in filter(None, (s.strip() for s in spec.split(","))):
            frame, sep, kind = item.partition("=")
            if not sep or not frame.strip().isdigit():
                raise ValueError(f"bad corruption {item!r} in {spec!r}: expected FRAME=KIND, e.g. 2=noise")
            out.append((int(frame), kind.strip()))
        return tuple(out)

    def corruption_options(self) -> dict:
        return dict(self.options)


@dataclass
class PredictionResult:
    """Outcome of :func:`run_prediction_experiment` over N episodes.

    Attributes:
        config: the settings.
        mse: condition (:data:`CONDITIONS`) -> per-pixel image MSE ``(N, horizon)`` of the
            predicted frames against the clean ground truth.
        alpha: condition -> α of the initial frames ``(N, n_init)`` (ones without α).
        z_pred: condition -> predicted latent means ``(N, horizon, Dz)``.
        states: ground truth of the predicted frames ``(N, horizon, Ds)``.
        example: one episode's frames for the prediction strip: ``"inputs"`` (the corrupted
            initial frames then the ground truth, ``(n_init + horizon, H, W)``) and per
            condition the filtered reconstructions then the predictions, same shape.
        episodes: the logs used.
    """

    config: PredictionConfig
    mse: dict
    alpha: dict
    z_pred: dict
    states: np.ndarray
    example: dict
    episodes: list

    def intervals(self) -> dict:
        """condition -> :class:`ConfidenceInterval` of the per-step mean MSE ``(horizon,)``."""
        c = self.config
        return {k: mean_ci(v, c.level, c.ci, seed=c.seed) for k, v in self.mse.items()}

    def summary(self) -> dict:
        """condition -> ``{"mse", "low", "high"}``: mean over the horizon with its interval
        (episodes are the independent samples), plus the ratios the paper's claim is about."""
        c = self.config
        out = {}
        for k, v in self.mse.items():
            ci = mean_ci(v.mean(axis=1), c.level, c.ci, seed=c.seed)
            out[k] = {"mse": float(ci.mean), "low": float(ci.low), "high": float(ci.high)}
        w, wo, clean = (out[k]["mse"] for k in ("corrupted, with α", "corrupted, without α",
                                                  "clean, without α"))
        out["ratio without/with α"] = wo / w
        out["ratio with α/clean"] = w / clean
        return out


def _batches(n: int, size: int):
    return [range(i, min(i + size, n)) for i in range(0, n, size)]


def _initialised_prediction(model, L_train: float, x_init, u_init, u_future, use_alpha: bool):
    """Filter ``x_init (B, n, 1, H, W)`` and roll out under ``u_future (B, H, Du)``.

    Returns:
        ``(alpha (B, n), reconstructions (B, n, 1, H, W) decoded from C_k z_k of the filtered
        means, Prediction)``.
    """
    import torch

    a, _ = model.encode(x_init)
    alpha = model.alpha(x_init, L_train) if use_alpha else None
    post = model.filter(a, u_init, alpha)
    recon = model.decode((post.C @ post.means.unsqueeze(-1)).squeeze(-1))
    pred = model.predict(post, u_future)
    return (torch.ones_like(a[..., 0]) if alpha is None else alpha), recon, pred


def _check_lengths(episodes, n_frames: int, what: str) -> None:
    short = [ep.path for ep in episodes if ep.n_frames < n_frames]
    if short:
        raise ValueError(
            f"{what} needs episodes of at least {n_frames} frames; {len(short)} of {len(episodes)} "
            f"are shorter (e.g. {short[0]}); lower the horizon or collect longer episodes (--frames)"
        )


def run_prediction_experiment(model, L_train: float, episodes: Sequence, config: PredictionConfig = PredictionConfig(),
                              progress: bool = True) -> PredictionResult:
    """The prediction experiment of section IV-A1 on logged validation episodes.

    For each episode: take the clean frames ``x_{1:n}`` (``n = n_init``), corrupt the frames
    ``config.corruptions`` names, encode, compute α (eq. 13) or not, Kalman-filter with the
    logged ``u_{1:n-1}`` (eqs. 9, 12), roll the latent mean out with ``u_{n:n+H-1}`` through
    the learned ``A_k, B_k`` and ``C_k`` (eqs. 2, 3, 7), decode, and score the per-pixel MSE
    against the logged clean frames ``x_{n+1:n+H}``. The clean initialisation is the baseline.

    Args:
        model: a :class:`~lgssm_ppl.model.LatentDynamicsModel` (put in eval mode here).
        L_train: the checkpoint's calibrated ``L̄_train``.
        episodes: :class:`~lgssm_ppl.mcap_log.Episode` s with at least ``n_init + horizon`` frames.
        config: :class:`PredictionConfig`.

    Returns:
        :class:`PredictionResult`.
    """
    import torch
    from tqdm import tqdm

    c = config
    n, H = c.n_init, c.horizon
    if len(episodes) < 2:
        raise ValueError(f"the prediction experiment needs at least 2 episodes, got {len(episodes)}")
    _check_lengths(episodes, n + H, "the prediction experiment")
    rng = np.random.default_rng(c.seed)
    which = {f - 1: kind for f, kind in c.corruptions}
    clean = np.stack([_clean(ep)[: n + H] for ep in episodes])  # (N, n+H, H, W)
    corrupted = np.stack([corrupt_frames(x[:n], which, rng, c.corruption_options()) for x in clean])
    u_all = np.stack([ep.actions[: n + H - 1] for ep in episodes]).astype(np.float32)
    states = np.stack([ep.states[n : n + H] for ep in episodes])
    mse = {k: [] for k in CONDITIONS}
    alphas = {k: [] for k in CONDITIONS}
    z_pred = {k: [] for k in CONDITIONS}
    example = {"inputs": np.concatenate([corrupted[0], clean[0, n:]]).astype(np.float64) / 255.0}
    model.eval()
    with torch.no_grad():
        for idx in tqdm(_batches(len(episodes), c.batch_size), desc="predict", unit="batch",
                        disable=not progress):
            idx = list(idx)
            truth = _frames_tensor(clean[idx, n:])
            u = torch.from_numpy(u_all[idx])
            inputs = {"corrupted": _frames_tensor(corrupted[idx]), "clean": _frames_tensor(clean[idx, :n])}
            for cond in CONDITIONS:
                x_in = inputs[cond.split(",")[0]]
                alpha, recon, pred = _initialised_prediction(model, L_train, x_in, u[:, : n - 1],
                                                             u[:, n - 1 :], "without" not in cond)
                mse[cond].append((pred.images.float() - truth).square().mean((-3, -2, -1)).numpy())
                alphas[cond].append(alpha.numpy())
                z_pred[cond].append(pred.z_means.numpy())
                if idx[0] == 0:
                    example[cond] = torch.cat([recon[0], pred.images[0]]).float().squeeze(-3).clamp(0, 1).numpy()
    cat = lambda d: {k: np.concatenate(v).astype(np.float64) for k, v in d.items()}  # noqa: E731
    return PredictionResult(c, cat(mse), cat(alphas), cat(z_pred), states, example,
                            [ep.path for ep in episodes])


# ------------------------------------------------------------------------- latent structure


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
    """

    z_smooth: np.ndarray
    states_smooth: np.ndarray
    z_pred: dict
    states_pred: np.ndarray
    measurements: dict
    state_names: tuple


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
    import torch
    from tqdm import tqdm

    from lgssm_ppl import kalman

    if not 0 <= n_obstructed <= n_init:
        raise ValueError(f"n_obstructed must be in [0, n_init={n_init}], got {n_obstructed}")
    T = min(ep.n_frames for ep in episodes)
    horizon = min(horizon, T - n_init)
    if horizon < 1:
        raise ValueError(f"episodes of {T} frames leave nothing to predict after {n_init} initial frames")
    rng = np.random.default_rng(seed)
    clean = np.stack([_clean(ep)[:T] for ep in episodes])
    u_all = torch.from_numpy(np.stack([ep.actions[: T - 1] for ep in episodes]).astype(np.float32))
    states = np.stack([ep.states[:T] for ep in episodes])
    obstructed = np.stack([corrupt_frames(x[:n_init], {int(k): "obstruction" for k in
                                                       rng.choice(n_init, n_obstructed, replace=False)}, rng,
                                           options)
                           for x in clean])
    z_s, z_pred = [], {"clean initialisation": [], "obstructed, without α": [], "obstructed, with α": []}
    model.eval()
    with torch.no_grad():
        for idx in tqdm(_batches(len(episodes), batch_size), desc="latents", unit="batch",
                        disable=not progress):
            idx = list(idx)
            x, u = _frames_tensor(clean[idx]), u_all[idx]
            a, _ = model.encode(x)
            post = model.filter(a, u)
            params = model.dynamics.params(post.A, post.B, post.C)
            filtered = kalman.Filtered(post.log_marginal, post.means, post.covs, post.pred_means, post.pred_covs)
            z_s.append(kalman.smooth(params, filtered, u).means.numpy())
            u_init, u_fut = u[:, : n_init - 1], u[:, n_init - 1 : n_init - 1 + horizon]
            for label, frames, use_alpha in (("clean initialisation", clean[idx, :n_init], False),
                                             ("obstructed, without α", obstructed[idx], False),
                                             ("obstructed, with α", obstructed[idx], True)):
                _, _, pred = _initialised_prediction(model, L_train, _frames_tensor(frames), u_init, u_fut, use_alpha)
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
            x = _frames_tensor(frames[:, None])  # (F, 1, 1, H, W): F sequences of one frame
            a, _ = model.encode(x)
            alpha = model.alpha(x, L_train)[:, 0].double().numpy()
            # eq. 12: R_k = R / α_k
            measurements[label] = (a[:, 0].double().numpy(), R[None] / alpha[:, None, None])
    n_states = states.shape[-1]
    return LatentStructure(
        z_smooth=np.concatenate(z_s).reshape(-1, model.config.z_dim),
        states_smooth=states.reshape(-1, n_states),
        z_pred={k: np.concatenate(v).reshape(-1, model.config.z_dim) for k, v in z_pred.items()},
        states_pred=states[:, n_init : n_init + horizon].reshape(-1, n_states),
        measurements=measurements,
        state_names=tuple(episodes[0].metadata.get("state_names", [f"s{i}" for i in range(n_states)])),
    )


# ---------------------------------------------------------------------------- OOD detection


@dataclass
class OODResult:
    """α of clean and corrupted frames and the ROC AUC of α separating them.

    Attributes:
        alpha: ``"clean"`` and each corruption kind -> α of every frame ``(N * T,)``.
        auc: kind -> ``P(α_clean > α_corrupted) + ½ P(=)`` (:func:`roc_auc`).
    """

    alpha: dict
    auc: dict


def ood_detection(model, L_train: float, episodes: Sequence, kinds: Sequence[str] = ("noise", "obstruction", "drop"),
                  seed: int = 0, batch_size: int = 16, options: dict | None = None,
                  progress: bool = True) -> OODResult:
    """ROC AUC of α (eq. 13) as a detector of corrupted frames, per corruption kind.

    Every frame of every episode is scored clean and once per kind with that corruption
    applied (each frame its own rectangle / noise draw); the clean frames are the positives.
    ``options``: extra :class:`~lgssm_ppl.tasks.corruptions.Corruption` settings.
    """
    import torch
    from tqdm import tqdm

    from lgssm_ppl.tasks.corruptions import Corruption

    rng = np.random.default_rng(seed)
    versions = {"clean": [_clean(ep) for ep in episodes]}
    for kind in kinds:
        versions[kind] = [Corruption(kind=kind, N_o=None, **(options or {})).apply(_clean(ep), rng)[0] for ep in episodes]
    alpha = {k: [] for k in versions}
    model.eval()
    with torch.no_grad():
        for k, eps in versions.items():
            for idx in tqdm(_batches(len(eps), batch_size), desc=f"α {k}", unit="batch", disable=not progress):
                x = torch.cat([_frames_tensor(eps[i]) for i in idx])  # (sum T, 1, H, W)
                alpha[k].append(model.alpha(x[:, None], L_train)[:, 0].double().numpy())
    alpha = {k: np.concatenate(v) for k, v in alpha.items()}
    return OODResult(alpha, {k: roc_auc(alpha["clean"], alpha[k]) for k in kinds})


# -------------------------------------------------------------------------------- control


def control_costs(episodes: Sequence) -> dict:
    """Tracking costs of closed-loop control logs (section IV-B), from the logged ground truth.

    Args:
        episodes: control-log :class:`~lgssm_ppl.mcap_log.Episode` s (metadata with
            ``goal_state``, ``use_alpha``, ``trial`` and the ``corruption`` schedule).

    Returns:
        ``(trial, "N_o=…, D=…", use_alpha) -> [cost, ...]`` over the repeats.
    """
    from lgssm_ppl.replay import tracking_cost_from_log

    costs: dict = {}
    for ep in episodes:
        m = ep.metadata
        cost = tracking_cost_from_log(ep)
        if cost is None or "use_alpha" not in m:
            raise ValueError(f"{ep.path} is not a control log (no goal_state / use_alpha in its metadata)")
        c = m.get("corruption") or {}
        label = "clean" if not c else f"N_o={c.get('N_o')}, D={c.get('D')}"
        costs.setdefault((int(m.get("trial", 0)), label, bool(m["use_alpha"])), []).append(cost)
    return costs


# ------------------------------------------------------------------- figures and sections


def record_prediction(result: PredictionResult, run_dir, order: int = 10):
    """Draw the prediction strip and MSE curves into ``RUN_DIR/figures`` and write the
    ``prediction`` report section (table of mean MSE with intervals, and the ratios)."""
    from pathlib import Path

    from lgssm_ppl import plots
    from lgssm_ppl.report import write_section

    c = result.config
    run_dir = Path(run_dir)
    corrupted = [f - 1 for f, _ in c.corruptions]
    what = ", ".join(f"frame {f} {k}" for f, k in c.corruptions) or "no corruption"
    ex = result.example
    plots.plot_prediction_strip(
        ex["inputs"], {"with α": ex["corrupted, with α"], "without α": ex["corrupted, without α"]},
        c.n_init, run_dir / "figures" / "prediction_strip.png", corrupted=corrupted,
        title=f"Top: ground truth (inputs: {what}); middle: with α; bottom: without α")
    intervals = result.intervals()
    steps = np.arange(1, c.horizon + 1)
    plots.plot_mse_curves(steps, {k: intervals[k] for k in CONDITIONS}, run_dir / "figures" / "prediction_mse.png",
                          title=f"Prediction MSE over {len(result.episodes)} episodes ({what})", level=c.level)
    summary = result.summary()
    rows = [[k, summary[k]["mse"], summary[k]["low"], summary[k]["high"], float(result.alpha[k].mean())]
            for k in CONDITIONS]
    pick = sorted({1, *range(5, c.horizon + 1, 5), c.horizon})
    step_rows = [[int(s)] + [float(intervals[k].mean[s - 1]) for k in CONDITIONS] for s in pick]
    text = (f"{c.n_init} initial frames ({what}) filtered, then {c.horizon} steps predicted with the logged "
            f"controls and decoded; per-pixel MSE against the clean ground truth over {len(result.episodes)} "
            f"validation episodes, {c.level:.0%} {'Student-t' if c.ci == 't' else 'bootstrap'} intervals. "
            f"MSE ratio without α / with α from the corrupted initialisation: "
            f"**{summary['ratio without/with α']:.2f}** (the paper's claim: >= 2); with α / clean initialisation: "
            f"**{summary['ratio with α/clean']:.2f}** (claim: <= 1.5).")
    return write_section(
        run_dir, "prediction", "Prediction from corrupted initial frames (IV-A1)", order=order, text=text,
        tables=[{"caption": "Mean 20-step MSE per initialisation", "columns":
                 ["initialisation", "MSE", "CI low", "CI high", "mean α of initial frames"], "rows": rows},
                {"caption": "Per-step MSE", "columns": ["step", *CONDITIONS], "rows": step_rows}],
        figures=[{"path": "figures/prediction_strip.png", "caption": "Prediction strip (cf. the paper's fig. 5)"},
                 {"path": "figures/prediction_mse.png", "caption": "Per-step MSE with confidence bands"}],
        data={"config": dataclasses.asdict(c), "summary": summary,
              "per_step": {k: {"mean": v.mean, "low": v.low, "high": v.high} for k, v in intervals.items()},
              "episodes": result.episodes})


def record_latent_structure(ls: LatentStructure, run_dir, order: int = 20):
    """Draw the three latent figures and write the ``latent`` report section."""
    from pathlib import Path

    from lgssm_ppl import plots
    from lgssm_ppl.report import write_section

    run_dir = Path(run_dir)
    names = [n.replace("_", " ") for n in ls.state_names]
    units = ["(rad)" if "angle" in n or n.startswith("q") else "" for n in names]
    colours = {f"{n} {u}".strip(): ls.states_smooth[:, i] for i, (n, u) in enumerate(zip(names, units))}
    plots.plot_latent_space(ls.z_smooth, colours, run_dir / "figures" / "latent_space.png",
                            title="RTS-smoothed latent means of clean episodes")
    angle = ls.states_pred[:, 0]
    plots.plot_predicted_latents({k: (v, angle) for k, v in ls.z_pred.items()},
                                 run_dir / "figures" / "predicted_latents.png",
                                 title=f"Predicted latents, coloured by ground-truth {names[0]}")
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


def record_ood(ood: OODResult, run_dir, order: int = 30):
    """Draw the α histograms and write the ``ood`` report section (AUC per corruption)."""
    from pathlib import Path

    from lgssm_ppl import plots
    from lgssm_ppl.report import write_section

    run_dir = Path(run_dir)
    plots.plot_alpha_histograms(ood.alpha, run_dir / "figures" / "alpha_hist.png", aucs=ood.auc)
    rows = [[k, float(ood.auc[k]), float(np.median(ood.alpha[k])), int(ood.alpha[k].size)] for k in ood.auc]
    return write_section(
        run_dir, "ood", "α as an out-of-distribution detector", order=order,
        text=f"ROC AUC of α separating clean frames (median α {np.median(ood.alpha['clean']):.3g}) from "
             "corrupted ones (Mann–Whitney statistic, ties counted ½).",
        tables=[{"caption": "ROC AUC per corruption", "columns": ["corruption", "AUC", "median α", "frames"],
                 "rows": rows}],
        figures=[{"path": "figures/alpha_hist.png", "caption": "α per frame condition"}],
        data={"auc": ood.auc})


def record_control(costs: dict, run_dir, order: int = 40):
    """Draw the tracking-cost box plots and write the ``control`` report section."""
    from pathlib import Path

    from lgssm_ppl import plots
    from lgssm_ppl.report import write_section

    run_dir = Path(run_dir)
    plots.plot_tracking_costs(costs, run_dir / "figures" / "tracking_costs.png")
    rows = []
    for cls in sorted({k[1] for k in costs}):
        w = [v for k, vs in costs.items() if k[1] == cls and k[2] for v in vs]
        wo = [v for k, vs in costs.items() if k[1] == cls and not k[2] for v in vs]
        rows.append([cls, len(w), float(np.mean(w)) if w else None, float(np.std(w)) if w else None,
                     float(np.mean(wo)) if wo else None, float(np.std(wo)) if wo else None,
                     (bool(np.mean(w) < np.mean(wo)) if w and wo else None)])
    return write_section(
        run_dir, "control", "Closed-loop control under occlusions (IV-B)", order=order,
        text="Cumulative squared joint tracking error from the logged ground truth, per occlusion class, "
             "with and without α under the same seeds.",
        tables=[{"caption": "Tracking cost per occlusion class", "columns":
                 ["occlusion class", "runs", "with α mean", "with α sd", "without α mean", "without α sd",
                  "with α lower"], "rows": rows}],
        figures=[{"path": "figures/tracking_costs.png", "caption": "Tracking costs (cf. fig. 6)"}],
        data={"costs": [[t, c, a, v] for (t, c, a), v in costs.items()]})
