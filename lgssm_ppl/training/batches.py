"""The windows a run trains and validates on, and the seeded order it takes them in.

Data order: the global batch of step ``s`` in epoch ``e`` is ``perm_e[i B : (i+1) B]``
(``i = s mod steps_per_epoch``, ``perm_e`` a permutation seeded by ``(seed, e)``), cut into
micro-batches ``m = 0, 1, ...``; rank ``r`` of a ``torchrun`` job takes those with
``m mod world_size = r``. A resumed run therefore repeats the uninterrupted one step for step,
and a ``torchrun`` job with the same micro-batches repeats the single-process run.
"""
from __future__ import annotations

import sys
from pathlib import Path
from typing import Iterator, Sequence

import torch

from lgssm_ppl.config import RunConfig
from lgssm_ppl.dataset import EpisodeDataset, finished_episode_files, stack_windows
from lgssm_ppl.training.objective import derived_seed

__all__ = ["collect_command", "collect_episodes", "train_val_sets", "extra_dataset", "MicroBatches", "micro_batches",
           "micro_batch_size"]


def collect_command(config: RunConfig, root: Path) -> str:
    """The ``lgssm collect`` command that writes the episodes ``config.data`` describes into ``root``."""
    d = config.data
    return (f"lgssm collect {d.task} --episodes {d.episodes} --frames {d.frames} "
            f"--seed {d.collect_seed} --option image_size={d.image_size} --out {root}")


def collect_episodes(config: RunConfig, root: Path, asked: bool, progress: bool = True) -> list[Path]:
    """The data folder ``root`` is empty: collect ``config.data``'s episodes into it when
    ``asked`` (``lgssm train --collect``), saying so on stderr, and return them; otherwise a
    ``ValueError`` naming the ``lgssm collect`` command that does it."""
    command = collect_command(config, root)
    if not asked:
        raise ValueError(f"{root} holds no episode logs (*.mcap); collect them first with "
                         f"`{command}`, or pass --collect to have lgssm train run that collection")
    from lgssm_ppl import rollout

    d = config.data
    print(f"lgssm train: --collect: {root} holds no episodes; collecting {d.episodes} {d.task!r} "
          f"episodes of {d.frames} frames into it first (as `{command}`)", file=sys.stderr)
    rollout.collect(d.task, d.episodes, root, seed=d.collect_seed, n_frames=d.frames,
                    task_options={"image_size": d.image_size}, progress=progress)
    return finished_episode_files(root)


def train_val_sets(config: RunConfig, root: Path, files: Sequence[Path]):
    """``(train_set, val_set)``: the windows of the episode ``files`` of ``root`` (one listing
    of the folder), split by episode; checked to fit the model and the batch size."""
    d = config.data
    kw = dict(window=d.window, stride=d.stride, val_fraction=d.val_fraction, seed=d.split_seed,
              files=files)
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
        C, H, W = tuple(sample["x"].shape[-3:])
        task = train_set.metadata.get("task")
        fit = [f"data.task={task}"] if task is not None and task != d.task else []
        m = config.model
        fit += [f"{k}={v}" for k, v, now in (
            ("data.image_size", H, d.image_size), ("model.image_size", H, m.image_size),
            ("model.channels", C, m.channels), ("model.u_dim", du, m.u_dim)) if v != now]
        if H != 64 and "conv" in (config.model.encoder, config.model.decoder):
            fit += ["model.encoder=mlp", "model.decoder=mlp"]  # the conv nets take 64 px
        raise ValueError(
            f"episodes in {root} have images {(C, H, W)} and controls of "
            f"dimension {du}, but the model expects images "
            f"{(config.model.channels, config.model.image_size, config.model.image_size)} and "
            f"model.u_dim={config.model.u_dim}; point --data at episodes of the recipe's task, "
            f"or train on these with {' '.join(fit)}"
        )
    from lgssm_ppl.plugins import observation_task

    task = train_set.metadata.get("task")
    if task is not None and observation_task(task) != observation_task(d.task):
        raise ValueError(f"episodes in {root} are of task {task!r}, but the recipe's data.task is "
                         f"{d.task!r}; pass data.task={task} (or --data a folder of {d.task!r} "
                         "episodes)")
    return train_set, val_set


def extra_dataset(config: RunConfig, root: Path, files: Sequence[Path]):
    """Every window of the episode ``files`` of ``root`` (an ``extra_data`` folder), checked to
    fit the model: same image shape and control size, a task with the same frames and physics."""
    from lgssm_ppl.plugins import observation_task

    d, m = config.data, config.model
    if not files:
        raise FileNotFoundError(f"--extra-data {str(root)!r}: no folder of episode logs there")
    dataset = EpisodeDataset(root, window=d.window, stride=d.stride, split="all",
                             val_fraction=0.0, seed=d.split_seed, files=files)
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


class MicroBatches(torch.utils.data.Sampler):
    """This rank's micro-batches, in order, from step ``start`` to the end of its epoch (the
    order of the module docstring)."""

    def __init__(self, n: int, batch: int, micro: int, seed: int, start: int, rank: int, world: int):
        self.n, self.batch, self.micro = n, batch, micro
        self.steps_per_epoch = n // batch
        self.epoch, first = divmod(start, self.steps_per_epoch)
        self.first, self.rank, self.world = first, rank, world
        g = torch.Generator().manual_seed(derived_seed(seed, "epoch", self.epoch))
        self.perm = torch.randperm(n, generator=g)

    def __iter__(self) -> Iterator[list[int]]:
        for i in range(self.first, self.steps_per_epoch):
            batch = self.perm[i * self.batch:(i + 1) * self.batch]
            for m in range(self.rank, self.batch // self.micro, self.world):
                yield batch[m * self.micro:(m + 1) * self.micro].tolist()

    def __len__(self) -> int:
        return (self.steps_per_epoch - self.first) * (self.batch // self.micro // self.world)


def micro_batches(config: RunConfig, train_set, rank: int, world_size: int, start: int):
    """``(epoch, loader)`` of this rank's micro-batches for the epoch that contains step ``start``."""
    t = config.train
    sampler = MicroBatches(len(train_set), t.batch_size, micro_batch_size(config, world_size), t.seed,
                           start, rank, world_size)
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
