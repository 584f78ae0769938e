"""Frozen run configurations and the recipes that build them.

A run is described by one :class:`RunConfig`: the model (:class:`ModelConfig`),
the data (:class:`DataConfig`: which task, how many episodes, how they are cut into windows) and
the optimisation (:class:`TrainConfig`). A recipe (``recipes/<name>.py``) builds one such config
and binds it to the module-level name ``CONFIG``; :func:`load_recipe` finds it by name or path.

Overrides name a field by its dotted path, e.g. ``model.z_dim=4``, ``train.lr=1e-3``,
``data.episodes=64``, ``name=my_run``; the value is parsed as the field's declared type and an
unknown key is a ``ValueError`` naming it and listing close matches
(:mod:`lgssm_ppl.overrides`).
"""
from __future__ import annotations

import dataclasses
import difflib
import importlib
import importlib.util
import math
import pkgutil
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping

from lgssm_ppl import recipes
from lgssm_ppl.overrides import apply_overrides, dataclass_from_dict, parse_overrides

__all__ = [
    "ModelConfig",
    "DataConfig",
    "TrainConfig",
    "RunConfig",
    "load_recipe",
    "recipe_names",
    "diff_configs",
]


def _check(condition: bool, message: str) -> None:
    if not condition:
        raise ValueError(message)


def _finite(x: float) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x)


def _positive(x: float) -> bool:
    """Finite and > 0 (NaN and inf fail)."""
    return _finite(x) and x > 0


@dataclass(frozen=True)
class ModelConfig:
    """Every size and option of :class:`LatentDynamicsModel`; defaults are the paper's pendulum
    (docs/reference/reference-settings.md)."""

    image_size: int = 64
    channels: int = 1
    z_dim: int = 3
    a_dim: int = 2
    u_dim: int = 1
    num_bases: int = 15
    rnn_hidden: int = 128
    encoder: str = "conv"  # "conv" (paper) or "mlp" (toy problems)
    decoder: str = "conv"
    encoder_channels: tuple = (32, 64, 128, 256)
    decoder_channels: tuple = (128, 64, 32)
    mlp_hidden: int = 64  # hidden width of the "mlp" encoder and decoder
    dynamics: str = "gru_filtered"  # DYNAMICS plugin: "gru_filtered", "gru_measurement", "constant"
    guide: str = "diag_normal"  # GUIDES plugin: "diag_normal", "delta"
    likelihood: str = "gaussian"  # LIKELIHOODS plugin: "gaussian", "laplace", "bernoulli"
    # s^2 = 1/2 makes -log p(x | a) the summed squared error of the released code
    likelihood_scale: float = math.sqrt(0.5)
    learn_likelihood_scale: bool = False
    Q_init: float = 0.08
    learn_Q: bool = False
    R_init: float = 1.0
    learn_R: bool = False
    init_cov: float = 20.0
    novelty: str = "combined"  # NOVELTY plugin of filter_images: "combined" (measured best, bench/novelty.py), "innovation", "scale", "recon", "paper" (eq. 13), "released"
    recon_weight: float = 1.0
    kl_weight: float = 1.0
    # filter_images re-linearises the dynamics at down-weighted frames (the GRU reads
    # alpha * filtered + (1 - alpha) * smoothed means; dynamics.filter_relinearized): at most
    # relinearize_passes passes (0 = the plain filter), each moving the points by
    # 1 - relinearize_damping of the way, until none moves by more than relinearize_tol.
    # Windows whose alpha are all 1 are filtered as by the plain filter. The damped, converged
    # passes predict corrupted starts best (docs/design/relinearization.md).
    relinearize_passes: int = 20
    relinearize_damping: float = 0.5
    relinearize_tol: float = 1e-3
    # bf16 autocast for the conv nets during training (module.train()): "auto" (measured per
    # CPU, lgssm_ppl.precision; bf16 only where it is faster), "true" or "false"; in eval mode
    # they run fp32 (more accurate, and faster for the few frames of control); the Kalman part
    # is fp32. A bool is read as "true"/"false".
    conv_bf16: str = "auto"

    def __post_init__(self):
        # deferred: lgssm_ppl.precision imports torch, and a config is read without it
        # (recipes, the command line)
        from lgssm_ppl.precision import normalize_setting

        object.__setattr__(self, "conv_bf16", normalize_setting(self.conv_bf16))
        for name in ("image_size", "channels", "z_dim", "a_dim", "num_bases", "rnn_hidden",
                     "mlp_hidden"):
            _check(getattr(self, name) >= 1,
                   f"model.{name} must be a positive size (>= 1), got {getattr(self, name)}")
        _check(self.u_dim >= 0, f"model.u_dim must be >= 0, got {self.u_dim}")
        _check(type(self.relinearize_passes) is int and self.relinearize_passes >= 0,
               f"model.relinearize_passes must be an int >= 0 (0 = the plain filter), got "
               f"{self.relinearize_passes!r}")
        _check(_finite(self.relinearize_damping) and 0.0 <= self.relinearize_damping < 1.0,
               f"model.relinearize_damping must be in [0, 1) (0 = undamped passes), got "
               f"{self.relinearize_damping!r}")
        _check(_finite(self.relinearize_tol) and self.relinearize_tol >= 0.0,
               f"model.relinearize_tol must be >= 0 (0 = always run relinearize_passes), got "
               f"{self.relinearize_tol!r}")
        for name in ("encoder_channels", "decoder_channels"):
            value = getattr(self, name)
            _check(
                len(value) >= 1 and all(type(c) is int and c >= 1 for c in value),
                f"model.{name} must be positive ints, written e.g. 32,64 (an empty tuple is "
                f"not allowed), got {','.join(map(str, value)) or '()'}",
            )
        for name in ("likelihood_scale", "Q_init", "R_init", "init_cov"):
            _check(_positive(getattr(self, name)),
                   f"model.{name} must be finite and > 0, got {getattr(self, name)}")
        _check(_positive(self.recon_weight),
               f"model.recon_weight must be finite and > 0, got {self.recon_weight}")
        _check(_finite(self.kl_weight) and self.kl_weight >= 0,
               f"model.kl_weight must be finite and >= 0 (0 drops the KL term), got "
               f"{self.kl_weight}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "ModelConfig":
        """Build from a dict (e.g. a checkpoint's); an unknown key or a value of the wrong type
        is a ``ValueError`` naming it; a missing key takes its default. A bool ``conv_bf16``
        is read as "true"/"false"."""
        if isinstance(d.get("conv_bf16"), bool):
            d = {**d, "conv_bf16": "true" if d["conv_bf16"] else "false"}
        return dataclass_from_dict(cls, d, "ModelConfig")


@dataclass(frozen=True)
class DataConfig:
    """Which episodes a run trains on and how they are cut into training windows.

    Attributes:
        task: ``TASKS`` plugin the episodes are collected from ("pendulum", "ur10").
        episodes: episodes collected when the data directory is empty.
        frames: frames ``T`` per collected episode (``T - 1`` controls).
        window: frames per training window (``window <= frames``).
        stride: frames between the starts of consecutive windows of one episode.
        val_fraction: fraction of the episodes held out for validation (split by episode).
        split_seed: seed of the episode split into train and validation.
        collect_seed: seed of the first collected episode (episode ``i`` uses ``collect_seed + i``).
        image_size: rendered side in pixels; must equal ``model.image_size``.
    """

    task: str = "pendulum"
    episodes: int = 2048
    frames: int = 32
    window: int = 16
    stride: int = 1
    val_fraction: float = 0.1
    split_seed: int = 0
    collect_seed: int = 0
    image_size: int = 64

    def __post_init__(self):
        _check(self.episodes >= 2, f"data.episodes must be >= 2 (train and val), got {self.episodes}")
        _check(self.frames >= 2, f"data.frames must be >= 2, got {self.frames}")
        _check(
            2 <= self.window <= self.frames,
            f"data.window must be in [2, data.frames={self.frames}], got {self.window}",
        )
        _check(self.stride >= 1, f"data.stride must be >= 1, got {self.stride}")
        _check(
            0.0 < self.val_fraction < 1.0,
            f"data.val_fraction must be in (0, 1), got {self.val_fraction}",
        )
        _check(self.image_size >= 8, f"data.image_size must be >= 8, got {self.image_size}")
        for name in ("split_seed", "collect_seed"):
            _check(getattr(self, name) >= 0, f"data.{name} must be >= 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation: Pyro SVI with Adam on the negative ELBO (eq. 8) per sequence.

    The global batch of ``batch_size`` windows is split into micro-batches of
    ``micro_batch_size`` windows, spread evenly over the processes of a ``torchrun`` job; each
    micro-batch draws its ELBO sample from a seed derived from ``(seed, step, micro-batch)``, so
    one process and several give the same result for the same config.

    Attributes:
        seed: fixes initialisation, data order and every ELBO sample.
        max_steps: optimiser steps of the whole run.
        max_time_s: wall-clock budget in seconds (0: none); the run stops and checkpoints when
            it is spent, and ``--resume`` continues it.
        batch_size: global batch, in windows.
        micro_batch_size: windows per forward pass; 0 means ``batch_size / world_size``.
        lr: Adam learning rate (the peak, with a schedule).
        lr_schedule: ``"constant"`` keeps ``lr`` throughout; ``"cosine"`` decays it from ``lr``
            at step 0 to ``lr_final`` at ``max_steps`` along half a cosine, so a long
            fine-tune settles instead of hovering at the noise floor of a large step. It
            depends on the step alone, so ``--resume`` continues the same curve.
        lr_final: learning rate at ``max_steps`` with ``lr_schedule="cosine"``.
        clip_norm: gradient-norm bound, applied to each network separately
            (encoder, decoder, dynamics, everything else).
        dynamics_warmup_steps: steps during which the dynamics network (the mixing network that
            weights the base matrices) is frozen, so the encoder, decoder and base matrices
            settle first (the authors' two-phase schedule); 0 trains everything from the start.
        kl_anneal_steps: steps over which the KL weight rises linearly from ``kl_anneal_start``
            to 1 (0: no annealing).
        kl_anneal_start: KL weight at step 0 when annealing.
        frame_dropout: probability that each frame after the first is left out of a training
            window (``mask = False``: neither reconstructed nor used as a measurement), so the
            dynamics learn to carry the state across missing frames, as they must when alpha
            rejects a corrupted one. Drawn per window and step from the run's seed. 0: off.
        frame_dropout_span: drop only among frames ``1 .. span - 1`` of each window, where
            the filter starts (the case of corrupted initial frames); the later frames train
            as without dropout. 0: every frame after the first.
        mirror: train on each window or its left-right mirror image (frames flipped along
            their width, controls negated), chosen with probability 1/2 per window and step
            from the run's seed, so that the model learns both directions of a symmetric
            system alike. Only for tasks whose ``mirror_symmetric`` is true (the pendulum);
            false: the windows as collected.
        log_every: steps between training-curve records (and progress-bar ELBO terms).
        eval_every: steps between validation ELBOs.
        val_size: validation windows evaluated each time (a fixed subset).
        checkpoint_every: steps between checkpoints (one is always written at the end).
        keep_checkpoints: also keep ``checkpoint_step%06d.pt`` for every checkpoint.
        calibrate: measure ``L̄_train`` (eq. 13) over the training set at the end.
        num_workers: DataLoader worker processes.
        fast_step: compute the negative ELBO directly, with the ``gru_filtered`` filter and its
            gradient in one C kernel each way (:mod:`lgssm_ppl.training.fast_step`; the same
            loss and gradients as ``Trace_ELBO`` on the model's Pyro pair). A plugin it does
            not cover runs the reference, with the reason on stderr. false: always Pyro's
            ``Trace_ELBO`` on ``model.model`` / ``model.guide``.
    """

    seed: int = 0
    max_steps: int = 10_000
    max_time_s: float = 0.0
    batch_size: int = 64
    micro_batch_size: int = 0
    lr: float = 3e-4
    lr_schedule: str = "constant"
    lr_final: float = 0.0
    clip_norm: float = 0.5
    dynamics_warmup_steps: int = 0
    kl_anneal_steps: int = 0
    kl_anneal_start: float = 1.0
    frame_dropout: float = 0.0
    frame_dropout_span: int = 0
    mirror: bool = False
    log_every: int = 10
    eval_every: int = 500
    val_size: int = 256
    checkpoint_every: int = 500
    keep_checkpoints: bool = False
    calibrate: bool = True
    num_workers: int = 0
    fast_step: bool = True

    def __post_init__(self):
        for name in ("max_steps", "batch_size", "log_every", "eval_every", "checkpoint_every", "val_size"):
            _check(getattr(self, name) >= 1, f"train.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("seed", "micro_batch_size", "dynamics_warmup_steps", "kl_anneal_steps", "num_workers"):
            _check(getattr(self, name) >= 0, f"train.{name} must be >= 0, got {getattr(self, name)}")
        _check(_finite(self.max_time_s) and self.max_time_s >= 0,
               f"train.max_time_s must be finite and >= 0 (0: no limit), got {self.max_time_s}")
        _check(_positive(self.lr), f"train.lr must be finite and > 0, got {self.lr}")
        _check(self.lr_schedule in ("constant", "cosine"),
               f"train.lr_schedule must be 'constant' or 'cosine', got {self.lr_schedule!r}")
        _check(_finite(self.lr_final) and 0.0 <= self.lr_final <= self.lr,
               f"train.lr_final must be in [0, train.lr={self.lr}], got {self.lr_final}")
        _check(_positive(self.clip_norm),
               f"train.clip_norm must be finite and > 0, got {self.clip_norm}")
        _check(_finite(self.frame_dropout) and 0.0 <= self.frame_dropout < 1.0,
               f"train.frame_dropout must be in [0, 1), got {self.frame_dropout}")
        _check(type(self.mirror) is bool,
               f"train.mirror must be true or false, got {self.mirror!r}")
        _check(type(self.fast_step) is bool,
               f"train.fast_step must be true or false, got {self.fast_step!r}")
        _check(type(self.frame_dropout_span) is int and self.frame_dropout_span >= 0,
               f"train.frame_dropout_span must be an int >= 0 (0: every frame), got "
               f"{self.frame_dropout_span!r}")
        _check(
            0.0 <= self.kl_anneal_start <= 1.0,
            f"train.kl_anneal_start must be in [0, 1], got {self.kl_anneal_start}",
        )
        _check(
            self.micro_batch_size == 0 or self.batch_size % self.micro_batch_size == 0,
            f"train.batch_size={self.batch_size} must be a multiple of "
            f"train.micro_batch_size={self.micro_batch_size}",
        )

    def lr_at(self, step: int) -> float:
        """Learning rate of optimiser step ``step`` (0-based)."""
        if self.lr_schedule == "constant":
            return self.lr
        frac = min(1.0, step / self.max_steps)
        return self.lr_final + (self.lr - self.lr_final) * 0.5 * (1.0 + math.cos(math.pi * frac))

    def kl_scale(self, step: int) -> float:
        """KL weight at optimiser step ``step`` (0-based)."""
        if self.kl_anneal_steps == 0:
            return 1.0
        frac = min(1.0, step / self.kl_anneal_steps)
        return self.kl_anneal_start + (1.0 - self.kl_anneal_start) * frac


# Keys that may change when a run is resumed: they decide how long it runs and what it
# records, never what a step computes.
RESUMABLE_KEYS = frozenset(
    {
        "name",
        "train.max_steps",
        "train.max_time_s",
        "train.log_every",
        "train.eval_every",
        "train.val_size",
        "train.checkpoint_every",
        "train.keep_checkpoints",
        "train.calibrate",
        "train.num_workers",
        "train.fast_step",  # the same loss and gradients either way
        "data.episodes",
        "data.collect_seed",
        # how filter_images runs, not what the model is
        "model.relinearize_passes",
        "model.relinearize_damping",
        "model.relinearize_tol",
    }
)


@dataclass(frozen=True)
class RunConfig:
    """Everything a training run depends on: its name, model, data and optimisation."""

    name: str = "run"
    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def __post_init__(self):
        _check(
            self.data.image_size == self.model.image_size,
            f"data.image_size={self.data.image_size} differs from "
            f"model.image_size={self.model.image_size}; set both to the same value",
        )

    def to_dict(self) -> dict:
        """Plain nested dict (str, int, float, bool, lists) for checkpoints and logs."""
        return {
            "name": self.name,
            "model": _plain(self.model.to_dict()),
            "data": _plain(dataclasses.asdict(self.data)),
            "train": _plain(dataclasses.asdict(self.train)),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "RunConfig":
        """Inverse of :meth:`to_dict`; an unknown key is a ``ValueError`` naming it."""
        unknown = set(d) - {"name", "model", "data", "train"}
        _check(not unknown, f"unknown run config key(s): {', '.join(sorted(unknown))}")
        return cls(
            name=d.get("name", "run"),
            model=ModelConfig.from_dict(d.get("model", {})),
            data=dataclass_from_dict(DataConfig, d.get("data", {}), "data"),
            train=dataclass_from_dict(TrainConfig, d.get("train", {}), "train"),
        )

    def override(self, *overrides: str, **values: Any) -> "RunConfig":
        """A copy with ``"key=value"`` strings and/or ``**{"key": value}`` applied."""
        return apply_overrides(self, {**parse_overrides(overrides), **values})


def _plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    return value


def diff_configs(a: Mapping[str, Any], b: Mapping[str, Any], prefix: str = "") -> dict[str, tuple]:
    """``{"dotted.key": (a_value, b_value)}`` for every leaf where two config dicts differ."""
    out: dict[str, tuple] = {}
    for key in sorted(set(a) | set(b)):
        va, vb = a.get(key, "<missing>"), b.get(key, "<missing>")
        if isinstance(va, Mapping) and isinstance(vb, Mapping):
            out.update(diff_configs(va, vb, f"{prefix}{key}."))
        elif _plain(va) != _plain(vb):
            out[f"{prefix}{key}"] = (va, vb)
    return out


# ---------------------------------------------------------------------------------------------
# Recipes


def recipe_names() -> list[str]:
    """Names of the recipes shipped in ``lgssm_ppl.recipes``."""
    return sorted(m.name for m in pkgutil.iter_modules(recipes.__path__)
                  if not m.name.startswith("_") and not m.ispkg)  # recipes/control: not a run


def _recipe_error(path: Path, err: Exception) -> str:
    """One line for an exception raised while running a recipe file: where and what."""
    line = getattr(err, "lineno", None) if isinstance(err, SyntaxError) else None
    if line is None:
        frames = [f for f in traceback.extract_tb(err.__traceback__)
                  if Path(f.filename).resolve() == path.resolve()]
        line = frames[-1].lineno if frames else None
    where = f"{path}, line {line}" if line else str(path)
    what = err.msg if isinstance(err, SyntaxError) else str(err)
    return (f"recipe file {where} failed to load: {type(err).__name__}: {what}; fix the file "
            "(it must run on its own and define CONFIG = RunConfig(...))")


def load_recipe(name_or_path: str, overrides: Iterable[str] | Mapping[str, Any] = ()) -> RunConfig:
    """The ``CONFIG`` of a recipe given by name (``"pendulum"``) or file path, overrides applied.

    Raises:
        ValueError: no such recipe, or the file defines no ``RunConfig`` named ``CONFIG``.
    """
    path = Path(name_or_path)
    if path.suffix == ".py":
        if not path.is_file():
            raise FileNotFoundError(f"recipe file {str(path)!r} does not exist")
        spec = importlib.util.spec_from_file_location(f"_lgssm_recipe_{path.stem}", path)
        module = importlib.util.module_from_spec(spec)
        try:
            spec.loader.exec_module(module)
        except Exception as err:  # noqa: BLE001 - any fault of the user's file, reported as one line
            raise ValueError(_recipe_error(path, err)) from err
    else:
        names = recipe_names()
        if name_or_path not in names:
            close = difflib.get_close_matches(name_or_path, names, n=3)
            hint = f" Did you mean {', '.join(close)}?" if close else ""
            raise ValueError(
                f"unknown recipe {name_or_path!r}.{hint} Known recipes: {', '.join(names)}; "
                f"or pass the path of a .py file that defines CONFIG"
            )
        module = importlib.import_module(f"lgssm_ppl.recipes.{name_or_path}")
    config = getattr(module, "CONFIG", None)
    if not isinstance(config, RunConfig):
        raise ValueError(
            f"recipe {name_or_path!r} must define CONFIG = RunConfig(...), found {type(config).__name__}"
        )
    if not isinstance(overrides, Mapping):
        overrides = parse_overrides(overrides)
    return apply_overrides(config, overrides)
