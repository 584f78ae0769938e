"""Logged episodes as the experiments read them: loading, clean frames, tensors, corruption.

Frames are uint8 ``(T, H, W)`` in the logs; :func:`frames_tensor` gives the model's float
``(*b, T, 1, H, W)`` in [0, 1] (by :func:`lgssm_ppl.tasks.base.unit_frames`, as the controller
and the training windows see them).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from lgssm_ppl.mcap_log import episode_logs, read_episode
from lgssm_ppl.tasks.base import unit_frames
from lgssm_ppl.tasks.corruptions import Corruption

__all__ = ["load_episodes", "clean_frames", "frames_tensor", "corrupt_frames", "check_lengths",
           "batches"]


def load_episodes(paths: Sequence, progress: bool = True) -> list:
    """Read MCAP episode logs (:func:`lgssm_ppl.mcap_log.read_episode`) with a progress bar.

    Args:
        paths: files, or folders whose ``*.mcap`` files are read in name order.
    """
    from tqdm import tqdm

    files = episode_logs(paths)
    return [read_episode(f) for f in tqdm(files, desc="read logs", unit="ep", disable=not progress)]


def clean_frames(ep) -> np.ndarray:
    """uint8 ``(T, H, W)``: the clean frames of an episode (what the camera really showed)."""
    return ep.images if ep.clean_images is None else ep.clean_images


def frames_tensor(frames: np.ndarray):
    """uint8 ``(*b, T, H, W)`` -> float32 tensor ``(*b, T, 1, H, W)`` in [0, 1]."""
    import torch  # on use only: reading and scoring logs (evaluation.control) runs without it

    return torch.from_numpy(unit_frames(frames))


def corrupt_frames(frames: np.ndarray, which: dict, rng: np.random.Generator,
                   options: dict | None = None) -> np.ndarray:
    """A copy of uint8 ``frames (T, H, W)`` with frame ``k`` corrupted by kind ``which[k]``.

    Args:
        frames: uint8 ``(T, H, W)``.
        which: 0-based frame index -> corruption kind (:data:`lgssm_ppl.tasks.corruptions.KINDS`).
        rng: source of the rectangles and noise.
        options: extra :class:`~lgssm_ppl.tasks.corruptions.Corruption` fields (e.g. ``noise_std``).
    """

    out = frames.copy()
    for k, kind in sorted(which.items()):
        if not 0 <= k < frames.shape[0]:
            raise ValueError(f"cannot corrupt frame {k} of an episode of {frames.shape[0]} frames")
        # one occurrence of one frame starting at k is placed exactly at k
        plan = Corruption(kind=kind, N_o=1, D=1, first=k, **(options or {})).plan(
            k + 1, frames.shape[1:], rng)
        out[k] = plan.apply(k, frames[k])
    return out


def check_lengths(episodes, n_frames: int, what: str) -> None:
    short = [ep.path for ep in episodes if ep.n_frames < n_frames]
    if short:
        raise ValueError(
            f"{what} needs episodes of at least {n_frames} frames; {len(short)} of {len(episodes)} "
            f"are shorter (e.g. {short[0]}); lower the horizon or collect longer episodes (--frames)"
        )


def batches(n: int, size: int) -> list[range]:
    """Index ranges of ``size`` items covering ``range(n)`` in order."""
    return [range(i, min(i + size, n)) for i in range(0, n, size)]
