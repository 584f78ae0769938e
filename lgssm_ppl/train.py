"""Pyro SVI training: the loop, its data order, resume, ``torchrun`` and the curves it records.

Objective (eq. 8): maximise, per sequence, the ELBO

    E_q(a|x) [ log p(x | a) + log p(a | u) - log q(a | x) ]

with ``log p(a | u)`` the exact Kalman marginal (eq. 9), estimated by Pyro's ``Trace_ELBO`` from
one reparameterised sample of ``a``. Adam minimises the negative ELBO averaged over the global
batch; gradient norms are clipped per network.

Determinism: the data order of epoch ``e`` is a permutation seeded by ``(seed, e)`` and the ELBO
sample of micro-batch ``m`` at step ``s`` by ``(seed, s, m)``, so a run resumed from a checkpoint
repeats, step for step, the run that was never interrupted, and a ``torchrun`` job with the same
micro-batches repeats the single-process run.

Command line (:mod:`lgssm_ppl.train_cli`): ``lgssm train RECIPE [--data DIR] [--out DIR]
[--resume] [--device cpu|cuda] [key=value ...]`` and ``lgssm calibrate CKPT [--data DIR]``.
The checkpoint format and α calibration live in :mod:`lgssm_ppl.checkpoint`.
"""
from __future__ import annotations

import contextlib
import datetime
import hashlib
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Mapping, Optional, Sequence

import torch
import torch.distributed as torch_dist
from torch import nn

from lgssm_ppl._atomic import LockedError, atomic_write, file_lock, remove_stale_temps
# the checkpoint names are re-exported here, their home before lgssm_ppl.checkpoint
from lgssm_ppl.checkpoint import (CHECKPOINT_NAME, calibrate, calibration_set, data_fingerprint,
                                  measure_novelty,
                                  load_checkpoint, load_model_state, measure_L_train,
                                  read_checkpoint, require_resumable, save_checkpoint,
                                  set_rng_state)
from lgssm_ppl.config import RESUMABLE_KEYS, ModelConfig, RunConfig, diff_configs
from lgssm_ppl.dataset import collate, episode_files, stack_windows

__all__ = [
    "ELBOLoss",
    "train_model",
    "calibrate",
    "load_checkpoint",
    "save_checkpoint",
    "measure_L_train",
    "micro_batch_size",
    "mixing_network_params",
    "read_curves",
    "CHECKPOINT_NAME",
]

CURVES_NAME = "metrics.jsonl"
PLOT_NAME = "curves.png"
_LOCK_NAME = ".lock"
_PLOT_INTERVAL_S = 60.0


# ---------------------------------------------------------------------------------------------
# The objective as a module, so DistributedDataParallel can wrap it


class ELBOLoss(nn.Module):
    """``forward(x, u, kl_scale) -> -ELBO`` summed over the batch (eq. 8), by ``Trace_ELBO``.

    Args:
        model: a :class:`~lgssm_ppl.model.LatentDynamicsModel`; its ``model`` and ``guide`` are
            the Pyro program pair.

    ``forward`` takes ``x (B, T, C, H, W)`` in [0, 1] and ``u (B, T-1, Du)`` and returns a scalar.
    """

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model
        import pyro.infer

        self.elbo = pyro.infer.Trace_ELBO()

    def forward(self, x: torch.Tensor, u: torch.Tensor, kl_scale: float = 1.0,
                mask: Optional[torch.Tensor] = None) -> torch.Tensor:
        return self.elbo.differentiable_loss(self.model.model, self.model.guide, x, u,
                                             mask=mask, kl_scale=kl_scale)


# ---------------------------------------------------------------------------------------------
# Seeds, processes, small helpers


def _derived_seed(*parts: Any) -> int:
    """A 63-bit seed that is a fixed function of ``parts`` (stable across processes and runs)."""
    digest = hashlib.sha256(":".join(map(str, parts)).encode()).digest()
    return int.from_bytes(digest[:8], "little") >> 1


@dataclass(frozen=True)
class _Process:
    rank: int
    world_size: int
    device: torch.device

    @property
    def main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def dropout_mask(t, batch: int, frames: int, *seed_parts) -> Optional[torch.Tensor]:
    """The training mask ``(batch, frames)`` bool of ``t.frame_dropout`` (a :class:`TrainConfig`;
    None when it is 0): frame 0 always kept, each later frame dropped with probability
    ``frame_dropout`` (only frames ``< frame_dropout_span`` where that is > 0), from a
    generator seeded by ``(t.seed, "dropout", *seed_parts)`` so that a resumed run draws the
    same masks."""
    if t.frame_dropout == 0.0:
        return None
    g = torch.Generator().manual_seed(_derived_seed(t.seed, "dropout", *seed_parts))
    keep = torch.rand(batch, frames, generator=g) >= t.frame_dropout
    keep[:, 0] = True
    if t.frame_dropout_span:
        keep[:, t.frame_dropout_span:] = True
    return keep


def mirror_windows(t, x: torch.Tensor, u: torch.Tensor, *seed_parts):
    """``train.mirror``: each window of ``x (B, T, C, H, W)``, ``u (B, T - 1, Du)`` replaced by
    its left-right mirror image (frames flipped along the width, controls negated) with
    probability 1/2, from a generator seeded by ``(t.seed, "mirror", *seed_parts)`` so that a
    resumed run draws the same. Returns ``(x, u)``, unchanged when ``t.mirror`` is false."""
    if not t.mirror:
        return x, u
    g = torch.Generator().manual_seed(_derived_seed(t.seed, "mirror", *seed_parts))
    flip = (torch.rand(x.shape[0], generator=g) < 0.5).to(x.device)
    x = torch.where(flip.view(-1, *([1] * (x.dim() - 1))), x.flip(-1), x)
    u = torch.where(flip.view(-1, *([1] * (u.dim() - 1))), -u, u)
    return x, u


def _check_mirror(config) -> None:
    """``train.mirror`` only where the task says its mirror image is an episode of it."""
    if not config.train.mirror:
        return
    from lgssm_ppl.tasks.base import require_mirror_symmetric

    require_mirror_symmetric(config.data.task, "train.mirror=true", repr(config.data.task),
                             fix="leave train.mirror=false for this task")


def _setup_process(device: str) -> _Process:
    """This process's rank and device; joins the ``torchrun`` process group when launched by it."""
    if device not in ("cpu", "cuda") and not device.startswith("cuda:"):
        raise ValueError(f"--device must be cpu or cuda, got {device!r}")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError("--device cuda was requested but no CUDA GPU is available; use --device cpu")
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    if world_size == 1:
        return _Process(0, 1, torch.device(device))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    if device.startswith("cuda"):
        torch.cuda.set_device(local_rank)
        dev = torch.device("cuda", local_rank)
    else:
        dev = torch.device("cpu")
    if not torch_dist.is_initialized():
        # Collection on rank 0 can take long; the others wait at a barrier meanwhile.
        torch_dist.init_process_group(
            backend="nccl" if dev.type == "cuda" else "gloo", timeout=datetime.timedelta(hours=6)
        )
    return _Process(torch_dist.get_rank(), torch_dist.get_world_size(), dev)


def _barrier(proc: _Process) -> None:
    if proc.distributed:
        torch_dist.barrier()


# ---------------------------------------------------------------------------------------------
# Data


def _ensure_episodes(config: RunConfig, root: Path, progress: bool) -> None:
    """Collect ``data.episodes`` episodes of ``data.task`` into ``root`` if it holds none."""
    if root.exists() and not root.is_dir():
        hint = f" (its folder is {str(root.parent)!r})" if root.suffix in (".mcap", ".part") else ""
        raise ValueError(f"--data {str(root)!r} is a file, expected a folder of episode logs"
                         f"{hint}; pass --data FOLDER")
    if episode_files(root):
        return
    from lgssm_ppl import rollout

    d = config.data
    print(
        f"lgssm train: {root} holds no episodes; collecting {d.episodes} {d.task!r} episodes "
        f"of {d.frames} frames",
        file=sys.stderr,
    )
    rollout.collect(
        d.task, d.episodes, root, seed=d.collect_seed, n_frames=d.frames,
        task_options={"image_size": d.image_size}, progress=progress,
    )


def _datasets(config: RunConfig, root: Path):
    from lgssm_ppl.dataset import EpisodeDataset

    d = config.data
    kw = dict(window=d.window, stride=d.stride, val_fraction=d.val_fraction, seed=d.split_seed)
    train_set = EpisodeDataset(root, split="train", **kw)
    val_set = EpisodeDataset(root, split="val", **kw)
    if len(train_set) < config.train.batch_size:
        raise ValueError(
            f"the training split of {root} has {len(train_set)} windows, fewer than "
            f"train.batch_size={config.train.batch_size}; collect more episodes (data.episodes) "
            f"or lower train.batch_size"
        )
    if len(val_set) == 0:
        raise ValueError(f"the validation split of {root} is empty; raise data.val_fraction or data.episodes")
    sample = train_set[0]
    du = sample["u"].shape[-1]
    if du != config.model.u_dim or tuple(sample["x"].shape[-3:]) != (
        config.model.channels, config.model.image_size, config.model.image_size
    ):
        raise ValueError(
            f"episodes in {root} have images {tuple(sample['x'].shape[-3:])} and controls of "
            f"dimension {du}, but the model expects images "
            f"{(config.model.channels, config.model.image_size, config.model.image_size)} and "
            f"model.u_dim={config.model.u_dim}; point --data at episodes of the recipe's task"
        )
    return train_set, val_set


def _extra_dataset(config: RunConfig, root: Path):
    """Every window of the episodes in ``root`` (an ``extra_data`` folder), checked to fit the
    model: same image shape and control size, a task with the same frames and physics."""
    from lgssm_ppl.dataset import EpisodeDataset
    from lgssm_ppl.plugins import observation_task

    d, m = config.data, config.model
    if not root.is_dir() or not episode_files(root):
        raise FileNotFoundError(f"--extra-data {str(root)!r}: no folder of episode logs there")
    dataset = EpisodeDataset(root, window=d.window, stride=d.stride, split="all",
                             val_fraction=0.0, seed=d.split_seed)
    meta = dataset.metadata
    want = [m.channels, m.image_size, m.image_size]
    task = meta.get("task")
    if list(meta.get("image_shape", want)) != want or int(meta.get("action_dim", m.u_dim)) != m.u_dim \
            or (task is not None and observation_task(task) != observation_task(d.task)):
        raise ValueError(
            f"--extra-data {str(root)!r} holds {task!r} episodes with images "
            f"{meta.get('image_shape')} and {meta.get('action_dim')} controls; the model "
            f"expects {d.task!r} (or a task with its frames) with images {want} and "
            f"{m.u_dim} controls")
    if len(dataset) == 0:
        raise ValueError(f"--extra-data {str(root)!r}: its episodes are shorter than the "
                         f"{d.window}-frame window")
    return dataset


class _MicroBatches(torch.utils.data.Sampler):
    """This rank's micro-batches, in order, from step ``start`` to the end of its epoch.

    Step ``s`` of epoch ``e`` takes windows ``perm_e[i B : (i+1) B]`` (``i = s mod steps_per_epoch``,
    ``perm_e`` seeded by ``(seed, e)``), cuts them into micro-batches ``m = 0, 1, ...`` of
    ``micro`` windows, and gives rank ``r`` those with ``m mod world_size = r``.
    """

    def __init__(self, n: int, batch: int, micro: int, seed: int, start: int, rank: int, world: int):
        self.n, self.batch, self.micro = n, batch, micro
        self.steps_per_epoch = n // batch
        self.epoch, first = divmod(start, self.steps_per_epoch)
        self.first, self.rank, self.world = first, rank, world
        g = torch.Generator().manual_seed(_derived_seed(seed, "epoch", self.epoch))
        self.perm = torch.randperm(n, generator=g)

    def __iter__(self) -> Iterator[list[int]]:
        for i in range(self.first, self.steps_per_epoch):
            batch = self.perm[i * self.batch:(i + 1) * self.batch]
            for m in range(self.rank, self.batch // self.micro, self.world):
                yield batch[m * self.micro:(m + 1) * self.micro].tolist()

    def __len__(self) -> int:
        return (self.steps_per_epoch - self.first) * (self.batch // self.micro // self.world)


def _micro_batches(config: RunConfig, train_set, proc: _Process, start: int):
    """``(epoch, loader)`` of this rank's micro-batches for the epoch that contains ``start``."""
    t = config.train
    sampler = _MicroBatches(len(train_set), t.batch_size, micro_batch_size(config, proc.world_size), t.seed, start,
                            proc.rank, proc.world_size)
    loader = torch.utils.data.DataLoader(
        train_set, batch_sampler=sampler, num_workers=t.num_workers,
        collate_fn=stack_windows,
    )
    return sampler.epoch, loader


def micro_batch_size(config: RunConfig, world_size: int) -> int:
    """Windows per forward pass for ``world_size`` processes; a ``ValueError`` if the global batch
    does not split evenly into micro-batches over them."""
    t = config.train
    micro = t.micro_batch_size or t.batch_size // world_size
    if micro == 0 or t.batch_size % micro or (t.batch_size // micro) % world_size:
        raise ValueError(
            f"train.batch_size={t.batch_size} cannot be split into micro-batches of "
            f"{t.micro_batch_size or 'batch_size/world_size'} windows spread evenly over "
            f"{world_size} processes; choose train.micro_batch_size so that "
            f"batch_size/micro_batch_size is a multiple of the process count"
        )
    return micro


# ---------------------------------------------------------------------------------------------
# Parameters: per-network clipping and the two-phase schedule


def _network_params(model: nn.Module) -> dict[str, list[nn.Parameter]]:
    """Parameters grouped by network (encoder, decoder, dynamics, rest) for per-network clipping."""
    groups: dict[str, list[nn.Parameter]] = {}
    seen: set[int] = set()
    for name in ("encoder", "decoder", "dynamics"):
        params = [p for p in getattr(model, name).parameters() if p.requires_grad]
        groups[name] = params
        seen.update(id(p) for p in params)
    groups["rest"] = [p for p in model.parameters() if p.requires_grad and id(p) not in seen]
    return {k: v for k, v in groups.items() if v}


def mixing_network_params(model: nn.Module) -> list[nn.Parameter]:
    """The dynamics network's own parameters: everything in ``model.dynamics`` except the base
    matrices and noise parameters every dynamics plugin shares (``LinearGaussianDynamics``)."""
    from lgssm_ppl.dynamics import LinearGaussianDynamics

    with torch.device("meta"):  # names only; a meta build draws nothing from the RNG
        shared = {n for n, _ in LinearGaussianDynamics(model.config).named_parameters()}
    return [p for n, p in model.dynamics.named_parameters() if n not in shared]


# ---------------------------------------------------------------------------------------------
# Curves


def _append_record(path: Path, record: Mapping[str, Any]) -> None:
    # One line per record, appended and flushed: a crash can only tear the last line,
    # which read_curves skips.
    with open(path, "a") as f:
        f.write(json.dumps(record) + "\n")
        f.flush()


def read_curves(path: str | os.PathLike) -> list[dict[str, Any]]:
    """The records of a run's ``metrics.jsonl`` (a torn last line is skipped)."""
    records = []
    path = Path(path)
    if path.is_dir():
        path = path / CURVES_NAME
    if not path.is_file():
        return records
    for line in path.read_text().splitlines():
        with contextlib.suppress(json.JSONDecodeError):
            records.append(json.loads(line))
    return records


def _truncate_curves(path: Path, step: int) -> None:
    """Keep only the records up to ``step`` (those a resumed run will not write again)."""
    kept = [r for r in read_curves(path) if r.get("step", 0) <= step]
    text = "".join(json.dumps(r) + "\n" for r in kept)
    atomic_write(path, lambda f: f.write(text.encode()))


def _terms(model: nn.Module, x: torch.Tensor, u: torch.Tensor, kl_scale: float) -> dict[str, float]:
    """Per-sequence ELBO parts for the progress bar and the curves: ``recon = -log p(x|a)`` and
    ``kl = log q(a|x) - log p(a|u)`` (one-sample estimates, ``model.loss_terms``)."""
    with torch.no_grad():
        t = model.loss_terms(x, u, kl_scale=kl_scale)
    return {"recon": -float(t["recon"]), "kl": float(t["kl"])}


@torch.no_grad()
def _validate(model: nn.Module, loss: ELBOLoss, val_set, config: RunConfig, device) -> dict[str, float]:
    """Negative ELBO per sequence (and its parts) over a fixed subset of the validation windows,
    with fixed ELBO samples, so that evaluations at different steps are comparable."""
    t = config.train
    g = torch.Generator().manual_seed(_derived_seed(t.seed, "val"))
    subset = torch.randperm(len(val_set), generator=g)[: t.val_size].tolist()
    micro = t.micro_batch_size or t.batch_size
    was_training = model.training
    model.eval()
    sums = {"loss": 0.0, "recon": 0.0, "kl": 0.0}
    for m, start in enumerate(range(0, len(subset), micro)):
        idx = subset[start:start + micro]
        x, u = collate(val_set, idx)
        x, u = x.to(device), u.to(device)
        torch.manual_seed(_derived_seed(t.seed, "val", m))
        sums["loss"] += float(loss(x, u))
        torch.manual_seed(_derived_seed(t.seed, "val-terms", m))
        for k, v in _terms(model, x, u, 1.0).items():
            sums[k] += v * len(idx)
    model.train(was_training)
    return {k: v / len(subset) for k, v in sums.items()}


# ---------------------------------------------------------------------------------------------
# The training loop


def _check_compatible(saved: Mapping[str, Any], config: RunConfig, path, allowed=RESUMABLE_KEYS) -> None:
    # the saved dict through today's converter, so an old checkpoint's spellings (a bool
    # conv_bf16) compare equal to their current form
    saved = RunConfig.from_dict(saved).to_dict()
    diff = {k: v for k, v in diff_configs(saved, config.to_dict()).items() if k not in allowed}
    if diff:
        lines = ", ".join(f"{k}: checkpoint {a!r} vs requested {b!r}" for k, a, b in
                          ((k, *v) for k, v in diff.items()))
        raise ValueError(
            f"checkpoint {path} was trained with a different config ({lines}); "
            f"resume with the checkpoint's values or start a new run with another --out"
        )


def _param_spread(model: nn.Module, proc: _Process) -> float:
    """Largest difference of any parameter between ranks (0 when DDP keeps them in step)."""
    flat = torch.cat([p.detach().reshape(-1).double() for p in model.parameters()])
    hi, lo = flat.clone(), flat.clone()
    if proc.distributed:
        torch_dist.all_reduce(hi, op=torch_dist.ReduceOp.MAX)
        torch_dist.all_reduce(lo, op=torch_dist.ReduceOp.MIN)
    return float((hi - lo).max())


@contextlib.contextmanager
def _own_run_directory(out: Path) -> Iterator[None]:
    """Hold ``out``'s lock for the run (one ``lgssm train`` per run directory; a second is a
    ``ValueError``), and remove the temp files a killed run's checkpoint writes left there."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        with file_lock(_lock_path(out), blocking=False):
            for name in (CHECKPOINT_NAME, "checkpoint_step*.pt", CURVES_NAME, PLOT_NAME):
                remove_stale_temps(out, name)
            yield
    except LockedError:
        raise ValueError(f"{out} is in use by another lgssm train run (it holds the folder's "
                         "lock); wait for it to end, or choose another --out") from None


def _lock_path(out: Path) -> Path:
    """What a run directory's lock is taken on: the folder itself on POSIX (no lock file in
    it), a ``.lock`` file in it elsewhere."""
    return out if os.name == "posix" else out / _LOCK_NAME


def train_model(config: RunConfig, data_dir: str | os.PathLike | None = None,
          out_dir: str | os.PathLike | None = None, *, resume: bool = False, device: str = "cpu",
          progress: bool = True, init_from: str | os.PathLike | None = None,
          extra_data: Sequence[str | os.PathLike] = ()) -> dict[str, Any]:
    """Train ``config`` with Pyro SVI; collect the episodes first if ``data_dir`` has none.

    Runs unchanged under ``torchrun --nproc_per_node N`` (DistributedDataParallel; gloo on CPU,
    nccl on CUDA): every rank takes its share of each global batch, rank 0 writes checkpoints,
    curves and the progress bar.

    Args:
        config: the run (see :mod:`lgssm_ppl.config` and ``recipes/``).
        data_dir: episodes directory; default ``<out_dir>/episodes``.
        out_dir: run directory; default ``logs/<config.name>``. Receives ``checkpoint.pt``
            (and ``checkpoint_step%06d.pt`` with ``train.keep_checkpoints``), ``metrics.jsonl``
            (one JSON record per line: ``split`` "train"/"val", ``step``, ``epoch``, ``loss`` =
            -ELBO per sequence, ``recon``, ``kl``, ...) and ``curves.png``.
        resume: continue from ``<out_dir>/checkpoint.pt``; without it an existing checkpoint is
            an error (nothing is overwritten by accident).
        device: ``"cpu"`` or ``"cuda"``.
        progress: show the tqdm bar (rank 0 only).
        init_from: fine-tune: start from the weights of this checkpoint (a path, or a shipped
            pretrained name such as ``"pendulum"``) instead of a fresh initialisation. Its model
            config must equal ``config.model`` (a ``ValueError`` names what differs); the
            optimiser, the step count and the schedules start afresh. Not with ``resume``.
        extra_data: more episode folders whose windows join the training split (all their
            episodes), e.g. closed-loop control logs collected with the model (on-policy
            data). Their frames and controls must fit the model (a ``ValueError`` says what
            differs); validation and the alpha calibration stay on ``data_dir``.

    The run directory belongs to one run at a time (a lock, held by rank 0): a second
    ``train_model`` into it is a ``ValueError``. Resuming a run that has reached
    ``train.max_steps`` changes nothing and returns its summary with ``finished`` true.

    Returns:
        summary dict: ``checkpoint`` (path), ``step``, ``epoch``, ``L_train``, ``val`` (last
        validation record), ``seconds``, ``seconds_per_step`` (this invocation), ``world_size``,
        ``finished`` (true when a resumed run had nothing left to do).
    """
    out = Path(out_dir) if out_dir is not None else Path("logs") / config.name
    # torchrun's rank is known before its process group is joined
    owner = _own_run_directory(out) if int(os.environ.get("RANK", "0")) == 0 else contextlib.nullcontext()
    with owner:
        return _train(config, data_dir, out, resume=resume, device=device, progress=progress,
                      init_from=init_from, extra_data=tuple(extra_data or ()))


def _init_weights(model: nn.Module, config: RunConfig, ref, device) -> tuple[list, int]:
    """Load the weights of checkpoint ``ref`` into ``model`` (fine-tuning, ``--init``).

    Returns:
        ``(lineage, steps)``: the stages that made ``ref`` (its own ``fine_tuned_from`` and
        then ``ref`` itself: steps, data fingerprint, path) and the optimiser steps they took in
        all, so a fine-tuned checkpoint says what it was trained on.
    """
    from lgssm_ppl.checkpoint import resolve_checkpoint

    path = resolve_checkpoint(ref)
    saved = read_checkpoint(path, map_location=device)
    mine = config.model.to_dict()
    theirs = ModelConfig.from_dict(saved["config"]["model"]).to_dict()
    # conv_bf16 and the re-linearisation are how the nets run, not what they are
    runs = {"conv_bf16", "relinearize_passes", "relinearize_damping", "relinearize_tol"}
    diff = {k: (theirs.get(k), v) for k, v in mine.items()
            if k not in runs and theirs.get(k) != v}
    if diff:
        lines = ", ".join(f"model.{k}: checkpoint {a!r} vs recipe {b!r}" for k, (a, b) in diff.items())
        raise ValueError(f"--init {path}: its model differs from the recipe's ({lines}); use a "
                         "recipe with the checkpoint's model settings")
    load_model_state(model, saved["model"], path)
    lineage = list(saved.get("fine_tuned_from") or [])
    lineage.append({"stage": len(lineage) + 1, "step": int(saved["step"]),
                    "data": saved.get("data"), "checkpoint": str(path)})
    return lineage, int(saved.get("steps_total", saved["step"]))


def _train(config: RunConfig, data_dir, out: Path, *, resume: bool, device: str,
           progress: bool, init_from=None, extra_data: tuple = ()) -> dict[str, Any]:
    from tqdm.auto import tqdm

    from lgssm_ppl.model import LatentDynamicsModel

    import pyro

    t0 = time.perf_counter()
    _check_mirror(config)
    # The model registers its parameters with pyro.module; a fresh store keeps a previous
    # run's tensors in this process from lingering there.
    pyro.clear_param_store()
    proc = _setup_process(device)
    t = config.train
    root = Path(data_dir) if data_dir is not None else out / "episodes"
    ckpt_path = out / CHECKPOINT_NAME
    curves_path = out / CURVES_NAME

    if proc.main:
        out.mkdir(parents=True, exist_ok=True)
        if ckpt_path.exists() and not resume:
            raise ValueError(f"{ckpt_path} exists; pass --resume to continue that run, or choose another --out")
        _ensure_episodes(config, root, progress)
    _barrier(proc)
    train_set, val_set = _datasets(config, root)
    extra_roots = [Path(p) for p in extra_data]
    if extra_roots:
        train_set = torch.utils.data.ConcatDataset(
            [train_set, *(_extra_dataset(config, p) for p in extra_roots)])
    micro = micro_batch_size(config, proc.world_size)
    steps_per_epoch = len(train_set) // t.batch_size

    torch.manual_seed(t.seed)
    model = LatentDynamicsModel(config.model).to(proc.device)
    conv = getattr(model.encoder, "choice", None) or getattr(model.decoder, "choice", None)
    if proc.main and conv is not None:
        from lgssm_ppl.precision import describe

        print(f"lgssm train: {describe(conv)}", file=sys.stderr)
    if init_from is not None:
        if resume:
            raise ValueError("--init starts a new run from a checkpoint's weights and --resume "
                             "continues a run: pass one of them")
    lineage, base_steps = None, 0  # the stages before this run (fine-tuning), their steps
    if init_from is not None:
        lineage, base_steps = _init_weights(model, config, init_from, proc.device)
    optimizer = torch.optim.Adam(model.parameters(), lr=t.lr)
    step, saved = 0, None
    if resume:
        if not ckpt_path.is_file():
            raise FileNotFoundError(f"--resume: no checkpoint at {ckpt_path}")
        saved = read_checkpoint(ckpt_path, map_location=proc.device)
        require_resumable(saved, ckpt_path)
        _check_compatible(saved["config"], config, ckpt_path)
        if int(saved["step"]) >= t.max_steps:
            # nothing left to do: the finished checkpoint stays as it is
            if proc.main:
                print(f"lgssm train: {ckpt_path} already finished at step {int(saved['step'])} "
                      f"(train.max_steps={t.max_steps}); nothing to do. Raise train.max_steps "
                      "to train on", file=sys.stderr)
            return {"checkpoint": str(ckpt_path), "step": int(saved["step"]),
                    "epoch": saved.get("epoch"), "L_train": saved.get("L_train"),
                    "val": (saved.get("metrics") or {}).get("val"), "seconds": 0.0,
                    "seconds_per_step": math.nan, "world_size": proc.world_size,
                    "stopped_early": False, "rank": proc.rank, "finished": True}
        load_model_state(model, saved["model"], ckpt_path)
        optimizer.load_state_dict(saved["optimizer"])
        set_rng_state({**saved["rng"], "torch": saved["rng"]["torch"].cpu()})
        step = int(saved["step"])
        if saved.get("fine_tuned_from") is not None:
            lineage = saved["fine_tuned_from"]
            base_steps = int(saved.get("steps_total", step)) - step
    data_info = data_fingerprint(root) if proc.main else None
    if proc.main and extra_roots:
        data_info["extra"] = [data_fingerprint(p) for p in extra_roots]
    if saved is not None and proc.main and saved["data"]["sha256"] != data_info["sha256"]:
        raise ValueError(
            f"--resume: the episodes in {root} differ from those {ckpt_path} was trained on "
            f"({saved['data']['root']}, {saved['data']['files']} files); resume with the same data"
        )
    if saved is not None and proc.main and [e["sha256"] for e in saved["data"].get("extra", [])] \
            != [e["sha256"] for e in data_info.get("extra", [])]:
        raise ValueError(f"--resume: the --extra-data folders differ from those {ckpt_path} was "
                         "trained with; resume with the same ones, in the same order")
    if proc.main:
        if resume:
            _truncate_curves(curves_path, step)
        elif curves_path.exists():
            curves_path.unlink()  # a run that died before its first checkpoint left nothing to keep
        _append_record(curves_path, {"split": "meta", "step": step, "config": config.to_dict(),
                                     "world_size": proc.world_size, "resumed": resume,
                                     "init_from": None if init_from is None else str(init_from)})

    loss_module = ELBOLoss(model)
    if proc.distributed:
        ddp = nn.parallel.DistributedDataParallel(
            loss_module, device_ids=[proc.device.index] if proc.device.type == "cuda" else None
        )
    else:
        ddp = loss_module
    groups = _network_params(model)
    mixing = mixing_network_params(model)
    parts_per_rank = t.batch_size // micro // proc.world_size
    # Each micro-batch's summed -ELBO times world/batch: DDP's gradient average over ranks
    # then equals the gradient of the mean -ELBO per sequence over the global batch.
    scale = proc.world_size / t.batch_size

    bar = tqdm(total=t.max_steps, initial=step, desc=f"train {config.name}", unit="step",
               disable=not (progress and proc.main), dynamic_ncols=True)
    last_val = (saved.get("metrics") or {}).get("val") if saved is not None else None
    start_step, stopped_early = step, False
    last_ckpt_step = step if resume else -1

    last_plot = [-math.inf]

    def checkpoint(L_train=None, final=False, novelty=None):
        spread = _param_spread(model, proc)
        if spread != 0.0:
            raise RuntimeError(f"parameters differ between ranks by up to {spread:g}; DDP lost sync")
        if proc.main:
            meta = dict(step=step, epoch=step // steps_per_epoch, L_train=L_train, data=data_info,
                        init_from=None if init_from is None else str(init_from),
                        metrics={"val": last_val}, steps_per_epoch=steps_per_epoch,
                        distributed={"world_size": proc.world_size, "param_spread": spread})
            if lineage is not None:
                meta.update(fine_tuned_from=lineage, steps_total=base_steps + step)
            if novelty is not None:  # every novelty score's training quantiles (lgssm calibrate's)
                meta["novelty_calibration"] = novelty.to_dict()
            save_checkpoint(ckpt_path, model, config, optimizer=optimizer, **meta)
            if t.keep_checkpoints:
                save_checkpoint(out / f"checkpoint_step{step:06d}.pt", model, config, optimizer=optimizer, **meta)
            # Drawing takes about a second: at the end, and at most once a minute before.
            if final or time.perf_counter() - last_plot[0] > _PLOT_INTERVAL_S:
                from lgssm_ppl.plots import plot_training_curves

                plot_training_curves(read_curves(curves_path), out / PLOT_NAME, t.dynamics_warmup_steps)
                last_plot[0] = time.perf_counter()
        _barrier(proc)

    model.train()
    while step < t.max_steps:
        epoch, loader = _micro_batches(config, train_set, proc, step)
        batches = iter(loader)
        for _ in range(step % steps_per_epoch, steps_per_epoch):
            kl_scale = t.kl_scale(step)
            for group in optimizer.param_groups:
                group["lr"] = t.lr_at(step)
            optimizer.zero_grad(set_to_none=True)
            local = torch.zeros((), dtype=torch.float64, device=proc.device)
            for j in range(parts_per_rank):
                x, u = next(batches)
                x, u = x.to(proc.device, non_blocking=True), u.to(proc.device, non_blocking=True)
                m = proc.rank + j * proc.world_size  # this micro-batch's index in the global batch
                x, u = mirror_windows(t, x, u, step, m)
                torch.manual_seed(_derived_seed(t.seed, "elbo", step, m))
                mask = dropout_mask(t, x.shape[0], x.shape[1], step, m)
                mask = None if mask is None else mask.to(proc.device)
                sync = j == parts_per_rank - 1 or not proc.distributed
                with contextlib.nullcontext() if sync else ddp.no_sync():
                    loss = ddp(x, u, kl_scale, mask) * scale
                    loss.backward()
                local += loss.detach().double()
            if not torch.isfinite(local):
                raise ValueError(
                    f"the ELBO became {float(local)} at step {step}; lower train.lr or check the data "
                    f"(last good checkpoint: {ckpt_path if last_ckpt_step >= 0 else 'none'})"
                )
            if proc.distributed:
                torch_dist.all_reduce(local)
                local /= proc.world_size
            if step < t.dynamics_warmup_steps:
                # Phase one: the mixing network stays at its initial weights.
                for p in mixing:
                    p.grad = None
            norms = {f"grad_{name}": float(torch.nn.utils.clip_grad_norm_(params, t.clip_norm))
                     for name, params in groups.items() if any(p.grad is not None for p in params)}
            optimizer.step()
            step += 1
            bar.update(1)

            if proc.main and (step % t.log_every == 0 or step == t.max_steps):
                torch.manual_seed(_derived_seed(t.seed, "terms", step))
                terms = _terms(model, x, u, kl_scale)
                record = {"split": "train", "step": step, "epoch": epoch, "loss": float(local),
                          **terms, "kl_scale": kl_scale, "lr": t.lr_at(step - 1), **norms,
                          "time": time.perf_counter() - t0}
                _append_record(curves_path, record)
                bar.set_postfix(loss=f"{float(local):.1f}", recon=f"{terms['recon']:.1f}",
                                kl=f"{terms['kl']:.1f}", refresh=False)
            if proc.main and (step % t.eval_every == 0 or step == t.max_steps):
                last_val = {"split": "val", "step": step, "epoch": epoch,
                            **_validate(model, loss_module, val_set, config, proc.device),
                            "time": time.perf_counter() - t0}
                _append_record(curves_path, last_val)
                bar.write(f"step {step}: val -ELBO {last_val['loss']:.2f} "
                          f"(recon {last_val['recon']:.2f}, kl {last_val['kl']:.2f})")
            over_time = t.max_time_s > 0 and time.perf_counter() - t0 > t.max_time_s
            if proc.distributed:
                flag = torch.tensor(float(over_time), device=proc.device)
                torch_dist.all_reduce(flag, op=torch_dist.ReduceOp.MAX)
                over_time = bool(flag)
            if step % t.checkpoint_every == 0 and step < t.max_steps and not over_time:
                checkpoint()
                last_ckpt_step = step
            if over_time or step >= t.max_steps:
                stopped_early = over_time and step < t.max_steps
                break
        if stopped_early:
            break
    bar.close()

    L_train = novelty = None
    if t.calibrate and proc.main and not stopped_early:
        L_train = measure_L_train(model, calibration_set(config, root), batch_size=micro,
                                  device=proc.device, progress=progress)
        # the novelty plugins' calibration too, so a trained model filters with α at once
        novelty = measure_novelty(model, config, root, batch_size=micro, device=proc.device,
                                  progress=progress)
    checkpoint(L_train, final=True, novelty=novelty)
    seconds = time.perf_counter() - t0
    done = step - start_step
    return {
        "checkpoint": str(ckpt_path), "step": step, "epoch": step // steps_per_epoch,
        "L_train": L_train, "val": last_val, "seconds": seconds,
        "seconds_per_step": seconds / done if done else math.nan,
        "world_size": proc.world_size, "stopped_early": stopped_early, "rank": proc.rank,
        "finished": False,
    }
