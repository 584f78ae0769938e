"""Training windows over a directory of episode logs, decoded once into a memory-mapped cache.

Item ``i`` is a window of ``T = window`` consecutive frames of one episode starting at
``start``: ``x`` float32 ``(T, 1, H, W)`` in [0, 1], ``u`` float32 ``(T-1, Du)`` with ``u[k]``
moving ``x[k]`` to ``x[k+1]``, and the ground truth ``state`` float32 ``(T, Ds)`` (evaluation only).
Windows start every ``stride`` frames. The split is by episode, so no validation frame was
seen in training.

The first use of a directory decodes every ``episode_*.mcap`` (CRCs checked) into
``DIR/.lgssm_cache/`` (uint8 images in one ``.npy``, read memory-mapped); later uses only
compare file names, sizes and modification times with the cache's index and rebuild it when
any differ (under a file lock, so concurrent processes build it once). A read-only folder
keeps its cache under the user cache folder instead (``lgssm_ppl.native.cache_dir()``).
Unfinished ``.mcap.part`` files are not training data and are ignored. A folder holds one
collection: episodes of different tasks, settings or seed ranges are a ``ValueError``.

A training run lists its folder once (:func:`finished_episode_files`: refused while a writer
holds the folder or ``.part`` files are there), builds every dataset from that list, and
records it (:func:`data_record`: names, sizes and a SHA-256 over names and bytes) in its
checkpoint; :func:`require_split_folder` and :func:`require_recorded_episodes` refuse a folder
that no longer holds exactly those episodes.
"""
from __future__ import annotations

import errno
import glob
import hashlib
import json
import os
import stat
import uuid
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from lgssm_ppl._atomic import atomic_write, atomic_write_text, file_lock, folder_busy
from lgssm_ppl.mcap_log import read_episode, read_metadata
from lgssm_ppl.tasks.base import unit_frames
from lgssm_ppl.tasks.corruptions import refuse_scene_data

__all__ = ["EpisodeDataset", "split_episodes", "episode_files", "finished_episode_files",
           "data_record", "require_split_folder", "require_recorded_episodes", "stack_windows",
           "collate"]

_CACHE_DIR = ".lgssm_cache"
_CACHE_VERSION = 2  # 2: the index records every shared setting (_SHARED)
_SPLITS = ("train", "val", "all")


def split_episodes(n: int, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Deterministic split of episodes ``0..n-1``: sorted ``(train, val)`` index arrays.

    ``round(val_fraction * n)`` episodes (at least 1 when ``0 < val_fraction`` and ``n > 1``) go
    to validation, chosen by a permutation drawn from ``seed``.
    """
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    n_val = int(round(val_fraction * n))
    if val_fraction > 0 and n > 1:
        n_val = min(max(n_val, 1), n - 1)
    perm = np.random.default_rng(seed).permutation(n)
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])


# what every episode of one training folder shares (one collection: lgssm_ppl.rollout.collect)
_SHARED = ("task", "image_shape", "action_dim", "state_names", "policy", "n_frames", "corruption",
           "control_period", "task_options")


def _check_seed_range(root: str, f: str, seed, first):
    """``(name, seed - index)`` of the first collected episode; a ``ValueError`` when episode
    ``f`` (``episode_NNNNN.mcap``) is not of the same seed range (seed ``SEED + index``)."""
    name = os.path.basename(f)
    digits = name[len("episode_"):-len(".mcap")]
    if not (name.startswith("episode_") and digits.isdigit() and isinstance(seed, int)):
        return first
    offset = seed - int(digits)
    if first is None:
        return name, offset
    if offset != first[1]:
        raise ValueError(
            f"{root} mixes episodes of two collections: {first[0]} is of seed range "
            f"{first[1]} + i but {name} has seed {seed} (expected {first[1] + int(digits)}); "
            "keep one collection per folder (lgssm collect into an empty --out)"
        )
    return first


def _user_cache_dir(root: str) -> str:
    """The cache of a folder that cannot hold its own (read-only): under the user cache
    folder, keyed by the folder's real path; the index's file fingerprints key its contents."""
    from lgssm_ppl.native import cache_dir

    key = hashlib.sha256(os.path.realpath(root).encode()).hexdigest()[:16]
    return os.path.join(cache_dir(), "episodes", f"{os.path.basename(os.path.realpath(root))}-{key}")


def _fingerprint(files: list[str]) -> list[list]:
    return [[os.path.basename(f), os.path.getsize(f), os.stat(f).st_mtime_ns] for f in files]


def _build_cache(root: str, files: list[str], cache_dir: str) -> dict:
    """Decode every file into ``cache_dir``; returns the index (written last, atomically)."""
    from tqdm import tqdm

    episodes, reference, seeds = [], None, None
    for f in tqdm(files, desc=f"decode {root}", unit="ep", disable=len(files) < 64):
        ep = read_episode(f)
        key = {k: ep.metadata.get(k) for k in _SHARED}
        refuse_scene_data(key["corruption"], f, "training or calibration")
        key["task_options"] = key["task_options"] or {}  # logs from before options were recorded
        if reference is None:
            reference = (f, key)
        elif key != reference[1]:
            diff = ", ".join(f"{k} {reference[1][k]!r} vs {key[k]!r}" for k in key
                             if key[k] != reference[1][k])
            raise ValueError(
                f"{root} mixes episodes of different tasks or settings: {os.path.basename(reference[0])} "
                f"and {os.path.basename(f)} differ in {diff}; keep one collection per folder "
                "(lgssm collect into an empty --out)"
            )
        seeds = _check_seed_range(root, f, ep.metadata.get("seed"), seeds)
        episodes.append((ep.images, ep.actions, ep.states))
    lengths = [len(im) for im, _, _ in episodes]
    token = uuid.uuid4().hex
    os.makedirs(cache_dir, exist_ok=True)
    # Actions are padded to one row per frame, so one offset array serves all three.
    Du = episodes[0][1].shape[1]
    arrays = {
        "images": np.concatenate([im for im, _, _ in episodes]),
        "actions": np.concatenate([np.vstack([a, np.full((1, Du), np.nan)]) for _, a, _ in episodes]),
        "states": np.concatenate([s for _, _, s in episodes]),
    }
    for name, array in arrays.items():
        atomic_write(os.path.join(cache_dir, f"{name}-{token}.npy"), lambda fh: np.save(fh, array),
                     fsync=False)
    index = {
        "version": _CACHE_VERSION,
        "token": token,
        "files": _fingerprint(files),
        "offsets": np.concatenate([[0], np.cumsum(lengths)]).tolist(),
        "metadata": reference[1],
    }
    atomic_write_text(os.path.join(cache_dir, "index.json"), json.dumps(index))
    for stale in glob.glob(os.path.join(cache_dir, "*.npy")):
        if token not in os.path.basename(stale):
            os.remove(stale)
    return index


class EpisodeDataset(Dataset):
    """Windows of consecutive frames from ``root/episode_*.mcap``.

    Args:
        root: directory written by ``lgssm collect``.
        window: frames per item ``T >= 1`` (the paper: 16 or 31 for the pendulum, 6 for UR10).
        stride: frames between consecutive window starts.
        split: ``"train"``, ``"val"`` or ``"all"``; by episode, see :func:`split_episodes`.
        val_fraction, seed: the split.
        files: the episode files of ``root`` to use, in order (default: every ``*.mcap`` in
            it, sorted), e.g. the one listing a training run takes of its folder.

    Items: ``{"x": (T, 1, H, W), "u": (T-1, Du), "state": (T, Ds)`` float32 tensors,
    ``"episode": int`` (index among the directory's sorted files), ``"start": int}``.
    """

    def __init__(self, root: str | os.PathLike, window: int, stride: int = 1, split: str = "train",
                 val_fraction: float = 0.1, seed: int = 0, files=None):
        root = os.fspath(root)
        if not os.path.isdir(root):
            raise FileNotFoundError(f"no episode directory {root}; write one with `lgssm collect`")
        if split not in _SPLITS:
            raise ValueError(f"split must be one of {_SPLITS}, got {split!r}")
        if window < 1 or stride < 1:
            raise ValueError(f"window and stride must be >= 1, got window={window}, stride={stride}")
        files = (sorted(glob.glob(os.path.join(root, "*.mcap"))) if files is None
                 else [os.fspath(f) for f in files])
        if not files:
            raise FileNotFoundError(f"{root} holds no .mcap episode files; write some with `lgssm collect`")
        cache_dir = os.path.join(root, _CACHE_DIR)
        try:
            index = self._fresh_index(root, files, cache_dir)
        except OSError as err:
            if err.errno not in (errno.EROFS, errno.EACCES, errno.EPERM):
                raise
            # a read-only dataset is still trainable: its cache goes to the user cache folder
            cache_dir = _user_cache_dir(root)
            index = self._fresh_index(root, files, cache_dir)
        token = index["token"]
        self.images, self.actions, self.states = (
            np.load(os.path.join(cache_dir, f"{name}-{token}.npy"), mmap_mode="r")
            for name in ("images", "actions", "states")
        )
        self.root, self.window, self.stride, self.split = root, int(window), int(stride), split
        self.files = files
        self.metadata = index["metadata"]
        offsets = np.asarray(index["offsets"])
        lengths = np.diff(offsets)
        short = np.flatnonzero(lengths < window)
        if short.size:
            raise ValueError(
                f"window={window} is longer than {short.size} episode(s) in {root}, e.g. "
                f"{files[short[0]]} with {lengths[short[0]]} frames; use window <= {lengths.min()}"
            )
        train, val = split_episodes(len(files), val_fraction, seed)
        self.episodes = {"train": train, "val": val, "all": np.arange(len(files))}[split]
        # (episode, start) of every window, in episode order.
        self._windows = np.array(
            [(e, s) for e in self.episodes for s in range(0, lengths[e] - window + 1, stride)],
            dtype=np.int64,
        ).reshape(-1, 2)
        self._offsets = offsets

    @classmethod
    def _fresh_index(cls, root: str, files: list[str], cache_dir: str) -> dict:
        """The index of ``cache_dir``, (re)built first if it does not match ``files``."""
        index = cls._load_index(cache_dir)
        if index is None or index["files"] != _fingerprint(files):
            # Several processes (the ranks of one torchrun job, two jobs on one directory) may
            # find the cache stale at once: the first to take the lock builds it, the others
            # then find it fresh.
            with file_lock(os.path.join(cache_dir, ".lock")):
                index = cls._load_index(cache_dir)
                if index is None or index["files"] != _fingerprint(files):
                    index = _build_cache(root, files, cache_dir)
        return index

    @staticmethod
    def _load_index(cache_dir: str) -> dict | None:
        try:
            with open(os.path.join(cache_dir, "index.json")) as fh:
                index = json.load(fh)
        except (OSError, ValueError):
            return None
        ok = index.get("version") == _CACHE_VERSION and all(
            os.path.exists(os.path.join(cache_dir, f"{n}-{index.get('token')}.npy"))
            for n in ("images", "actions", "states"))
        return index if ok else None

    def __len__(self) -> int:
        return len(self._windows)

    def __getitem__(self, i: int) -> dict:
        if not -len(self) <= i < len(self):
            raise IndexError(f"window {i} out of range for {len(self)} windows")
        episode, start = (int(v) for v in self._windows[i])
        a = self._offsets[episode] + start
        b = a + self.window
        return {
            "x": torch.from_numpy(unit_frames(self.images[a:b])),  # (T, 1, H, W)
            "u": torch.from_numpy(np.asarray(self.actions[a:b - 1], dtype=np.float32)),
            "state": torch.from_numpy(np.asarray(self.states[a:b], dtype=np.float32)),
            "episode": episode,
            "start": start,
        }


def episode_files(root) -> list[Path]:
    """The ``*.mcap`` episode logs of the folder ``root`` in name order (none if it is no folder)."""
    root = Path(root)
    return sorted(root.glob("*.mcap")) if root.is_dir() else []


def finished_episode_files(root, flag: str = "--data") -> list[Path]:
    """The episode logs of ``root``, listed once, from a folder no writer is adding to.

    Raises:
        ValueError: a process holds the folder's writer lock ("another lgssm process is
            writing DIR (pid N)") or ``.part`` files are there (a collection running without
            the lock, or killed: resume it with the same ``lgssm collect`` command); ``root``
            is a file; an ``*.mcap`` in it is no regular file (a FIFO, a folder).
    """
    root = Path(root)
    if root.exists() and not root.is_dir():
        hint = f" (its folder is {str(root.parent)!r})" if root.suffix in (".mcap", ".part") else ""
        raise ValueError(f"{flag} {str(root)!r} is a file, expected a folder of episode logs"
                         f"{hint}; pass {flag} FOLDER")
    busy = folder_busy(root) if root.is_dir() else None
    files = episode_files(root)
    for f in files:  # a FIFO would block the first read forever, a folder fail it obscurely
        if not stat.S_ISREG(os.stat(f).st_mode):
            raise ValueError(f"{flag}: {f} is not a regular file (an episode log is one); remove it "
                             "or move it out of the folder")
    if busy is not None:
        reason = busy.split("; ")[0]  # what is going on; the fix is the reader's own
        raise ValueError(f"{flag}: {reason}; use it once that collection has finished (a "
                         "killed one resumes with the same lgssm collect command)")
    return files


def data_record(root, files) -> dict:
    """What a checkpoint records of the episodes it was trained on: ``root`` (resolved),
    ``files`` (how many), ``listing`` (``[name, size]`` of each, in order), ``sha256`` (over
    each file's name and bytes, in order) and the ``task_options`` of the first episode (e.g.
    a pendulum's ``torque_limit``), and what the episodes cost to collect: ``control_steps``
    (actions) and ``environment_steps`` (simulator steps, :func:`environment_steps`)."""
    h = hashlib.sha256()
    listing = []
    control, simulator = 0, 0
    for path in map(Path, files):
        meta = read_metadata(path)
        actions, substeps = episode_cost(meta)
        control += actions
        simulator = None if simulator is None or substeps is None else simulator + actions * substeps
        h.update(path.name.encode())
        size = 0
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
                size += len(block)
        listing.append([path.name, size])
    options = read_metadata(files[0]).get("task_options") if files else None
    return {"root": str(Path(root).resolve()), "files": len(listing), "listing": listing,
            "sha256": h.hexdigest(), "task_options": dict(options or {}),
            "control_steps": control, "environment_steps": simulator}


def episode_cost(meta: dict) -> tuple[int, int | None]:
    """``(actions, substeps)`` of an episode from its metadata: the controls it applied
    (``n_frames - 1``) and its task's simulator steps per control step (``Task.substeps``),
    ``None`` where the task is not registered here (an imported recording)."""
    from lgssm_ppl.plugins import TASKS

    actions = max(int(meta.get("n_frames") or 0) - 1, 0)
    name = meta.get("task")
    try:
        substeps = int(TASKS.get(name).substeps) if isinstance(name, str) else None
    except (KeyError, ValueError, ImportError, AttributeError, TypeError):
        substeps = None
    return actions, substeps


def environment_steps(data: dict | None, lineage=()) -> int | None:
    """The simulator steps of every episode a checkpoint learned from: its data record's
    ``environment_steps`` (:func:`data_record`), its extra folders' and those of the stages it
    was fine-tuned from (``fine_tuned_from``), each data set counted once (by its SHA-256), as
    the benchmarks count the environment steps of a method's data. ``None`` when a record does
    not say (a checkpoint from before the count, or a recording from no registered task)."""
    records = [data, *((data or {}).get("extra") or []),
               *[(stage or {}).get("data") for stage in lineage or ()]]
    seen, total = set(), 0
    for record in records:
        if not isinstance(record, dict) or record.get("environment_steps") is None:
            return None
        if record.get("sha256") in seen:
            continue
        seen.add(record.get("sha256"))
        total += int(record["environment_steps"])
    return total


def require_split_folder(record, files, fix: str) -> None:
    """A ``ValueError`` unless the episode ``files`` of a data folder are those a checkpoint's
    data ``record`` (:func:`data_record`) names: the same names and sizes where it lists them,
    else as many. The training/validation split is a permutation of the folder's files: in
    another folder it would hand validation episodes to training and back. ``fix`` ends the
    message (what to pass instead)."""
    if not record:
        return
    listed = record.get("listing")
    if listed is not None:
        now = {Path(f).name: Path(f).stat().st_size for f in files}
        try:
            then = {str(name): int(size) for name, size in listed}
        except (TypeError, ValueError):
            raise ValueError("the checkpoint's data record lists its episodes in no form this "
                             "version reads ([name, size] pairs); the checkpoint is damaged") from None
        added = sorted(set(now) - set(then))
        removed = sorted(set(then) - set(now))
        changed = sorted(n for n in set(now) & set(then) if now[n] != then[n])
        parts = [f"{len(v)} {k} ({', '.join(v[:3])}{', ...' if len(v) > 3 else ''})"
                 for k, v in (("added", added), ("missing", removed), ("changed in size", changed)) if v]
        if parts:
            raise ValueError(f"the data folder does not hold the {len(then)} episodes the checkpoint "
                             f"was trained on: {'; '.join(parts)}; {fix}")
    elif record.get("files") is not None and int(record["files"]) != len(files):
        raise ValueError(
            f"the data folder holds {len(files)} episodes but the checkpoint was trained on a folder "
            f"of {record['files']}, so its split cannot be rebuilt; {fix}")


def require_recorded_episodes(record, root, files, what: str) -> None:
    """:func:`require_split_folder`, then the same SHA-256 over names and bytes as ``record``:
    a ``ValueError`` (prefixed with ``what``, e.g. ``"lgssm calibrate: run/checkpoint.pt"``)
    unless the episode ``files`` of ``root`` are exactly those the checkpoint was trained on."""
    fix = "pass --data the folder it was trained on, as it was then"
    try:
        require_split_folder(record, files, fix)
    except ValueError as err:
        raise ValueError(f"{what}: --data {root}: {err}") from None
    if record and record.get("sha256") is not None and data_record(root, files)["sha256"] != record["sha256"]:
        raise ValueError(f"{what}: --data {root}: the episodes differ in content from those it was "
                         f"trained on (their SHA-256 differs); {fix}")


def stack_windows(items) -> tuple[torch.Tensor, torch.Tensor]:
    """Dataset items ``{"x": (T, C, H, W), "u": (T-1, Du)}`` stacked into float32 ``x (B, T, C, H, W)``
    and ``u (B, T-1, Du)``."""
    x = torch.stack([torch.as_tensor(it["x"], dtype=torch.float32) for it in items])  # (B, T, C, H, W)
    u = torch.stack([torch.as_tensor(it["u"], dtype=torch.float32) for it in items])  # (B, T-1, Du)
    return x, u


def collate(dataset, indices) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`stack_windows` of ``dataset[i]`` for ``i`` in ``indices``."""
    return stack_windows([dataset[int(i)] for i in indices])
