"""Episodes: one runner for data collection and closed-loop control, and the collection of
exploration episodes (``lgssm collect``).

An episode of ``T`` frames (section IV): for k = 0..T-1 the camera frame ``x_k`` is rendered,
corrupted if a corruption is scheduled for it (the simulator never is; a scene kind renders
the same instant again in a perturbed scene, :mod:`lgssm_ppl.tasks.scene`), logged with its
clean copy on ``/camera/image_clean``, its label (what was perturbed; for a scene kind the
share of the system's pixels it changed) and the ground truth; for k < T-1 the policy sees
the corrupted frame and returns ``u_k``, which advances the simulation by one control period to ``x_{k+1}``. Everything is a function
of the episode's seed, so collection gives the same files whatever the number of workers.
"""
from __future__ import annotations

import dataclasses
import glob
import itertools
import json
import os
import warnings
from collections.abc import Sequence
from typing import Protocol

import numpy as np

from lgssm_ppl._atomic import folder_lock
from lgssm_ppl.mcap_log import (
    ACTION_TOPIC,
    CLEAN_IMAGE_TOPIC,
    CORRUPTION_TOPIC,
    IMAGE_TOPIC,
    REWARD_TOPIC,
    STATE_TOPIC,
    EpisodeWriter,
)

__all__ = ["Policy", "ExplorationPolicy", "Rollout", "run_episode", "episode_path", "collect",
           "existing_episodes"]


class Policy(Protocol):
    """What :func:`run_episode` drives.

    ``act(k, image_seen, clean_image)`` gets float32 ``(1, H, W)`` images in [0, 1] (the clean one
    is for logging and oracles only: a fair controller ignores it) and returns the control
    ``u_k`` ``(Du,)`` and ``extra``: ``topic -> JSON payload`` logged at frame ``k``'s time
    (``/latent``, ``/alpha``, ``/mpc/plan``).
    """

    name: str

    def reset(self, task) -> None: ...

    def act(self, k: int, image_seen: np.ndarray, clean_image: np.ndarray) -> tuple[np.ndarray, dict]: ...


class ExplorationPolicy:
    """The task's zero-mean Gaussian exploration with action repeat 3 (section IV)."""

    name = "exploration"

    def __init__(self, seed: int | np.random.SeedSequence):
        self._seed = seed
        self._policy = None

    def reset(self, task) -> None:
        self._policy = task.exploration_policy(np.random.default_rng(self._seed))

    def act(self, k, image_seen, clean_image):
        return self._policy(k), {}


@dataclasses.dataclass
class Rollout:
    """What an episode produced (also in its log at ``path``).

    Attributes:
        path: the MCAP file written.
        images: uint8 ``(T, H, W)`` as the policy saw them; ``clean_images`` before corruption.
        actions: float64 ``(T-1, Du)`` applied (after clipping to the bounds).
        states: float64 ``(T, Ds)`` ground truth.
        corrupted: bool ``(T,)``.
        sim_warnings: MuJoCo warnings raised during the episode, by name (empty when none).
        rewards: float64 ``(T-1,)``, the task's own reward of each step
            (:meth:`~lgssm_ppl.tasks.base.Task.step_reward`, logged on ``/reward``), or None for
            a task without one.
    """

    path: str
    images: np.ndarray
    clean_images: np.ndarray
    actions: np.ndarray
    states: np.ndarray
    corrupted: np.ndarray
    sim_warnings: dict
    rewards: np.ndarray | None = None


def run_episode(
    task,
    policy: Policy,
    n_frames: int,
    path: str | os.PathLike,
    seed: int,
    corruption=None,
    *,
    start_state: np.ndarray | None = None,
    metadata: dict | None = None,
) -> Rollout:
    """Run and log one episode of ``n_frames`` frames.

    Args:
        task: a :class:`lgssm_ppl.tasks.base.Task`.
        policy: see :class:`Policy`; ``reset(task)`` is called after the task is reset.
        n_frames: ``T >= 1``.
        path: the ``.mcap`` file to write (through ``.mcap.part``, see :mod:`lgssm_ppl.mcap_log`).
        seed: episode seed: the task's random start and the corruption schedule derive from it.
        corruption: a :class:`lgssm_ppl.tasks.corruptions.Corruption` or ``None``.
        start_state: ground-truth start instead of the seeded random one.
        metadata: extra keys for the episode record (e.g. the checkpoint hash for control).

    Returns:
        a :class:`Rollout`.
    """
    if n_frames < 1:
        raise ValueError(f"an episode needs at least 1 frame, got n_frames={n_frames}")
    task_seed, corruption_seed = np.random.SeedSequence(seed).spawn(2)
    _, H, W = task.image_shape
    # drawn before the reset: a scene perturbation may rebuild the task's model with its
    # additions (mocap bodies, textures), which a reset must follow
    plan = (corruption.plan(n_frames, (H, W), np.random.default_rng(corruption_seed), task=task)
            if corruption else None)
    try:
        return _run(task, policy, n_frames, path, seed, corruption, plan, task_seed, start_state,
                    metadata)
    finally:
        if plan is not None:
            plan.close()


def _run(task, policy, n_frames, path, seed, corruption, plan, task_seed, start_state,
         metadata) -> Rollout:
    """:func:`run_episode` once the corruption plan is drawn."""
    from lgssm_ppl.tasks.base import check_action, unit_frames

    task.reset(seed=int(task_seed.generate_state(1)[0]), state=start_state)
    policy.reset(task)
    record = {
        "task": task.name,
        "seed": int(seed),
        "policy": policy.name,
        "corruption": corruption.to_dict() if corruption else None,
        "n_frames": int(n_frames),
        "image_shape": list(task.image_shape),
        "action_dim": int(task.action_dim),
        "action_low": task.action_low.tolist(),
        "action_high": task.action_high.tolist(),
        "state_names": list(task.state_names),
        "state_coordinates": [c.to_dict() for c in task.coordinates],
        "control_period": float(task.control_period),
        "start_state": None if start_state is None else np.asarray(start_state).tolist(),
        **(metadata or {}),
    }
    seen, clean, actions, states, rewards = [], [], [], [], []
    dt = task.control_period
    with EpisodeWriter(path, record) as writer:
        for k in range(n_frames):
            t = k * dt
            x = task.render()
            x_seen = plan.apply(k, x) if plan is not None else x
            s = task.state()
            writer.log_image(IMAGE_TOPIC, x_seen, t)
            if plan is not None:
                writer.log_image(CLEAN_IMAGE_TOPIC, x, t)
                writer.log(CORRUPTION_TOPIC, {"step": k, **plan.labels[k]}, t)
            writer.log_vector(STATE_TOPIC, k, s, t)
            seen.append(x_seen)
            clean.append(x)
            states.append(s)
            if k < n_frames - 1:
                u, extra = policy.act(k, unit_frames(x_seen), unit_frames(x))
                u = check_action(task, u)
                for topic, payload in extra.items():
                    writer.log(topic, payload, t)
                writer.log_vector(ACTION_TOPIC, k, u, t + 0.5 * dt)
                if plan is not None:
                    plan.before_step()
                task.step(u)
                actions.append(u)
                reward = task.step_reward()
                if reward is not None:
                    writer.log(REWARD_TOPIC, {"step": k, "reward": float(reward)}, t + 0.5 * dt)
                    rewards.append(float(reward))
            writer.flush()
    sim_warnings = task.warnings()
    if sim_warnings:
        warnings.warn(f"MuJoCo warnings in episode {path}: {sim_warnings}", RuntimeWarning, stacklevel=2)
    return Rollout(
        path=os.fspath(path),
        images=np.stack(seen),
        clean_images=np.stack(clean),
        actions=np.array(actions, dtype=np.float64).reshape(n_frames - 1, task.action_dim),
        states=np.stack(states),
        corrupted=plan.corrupted if plan is not None else np.zeros(n_frames, bool),
        sim_warnings=sim_warnings,
        rewards=np.array(rewards, dtype=np.float64) if len(rewards) == n_frames - 1 else None,
    )


def episode_path(out_dir: str | os.PathLike, index: int) -> str:
    return os.path.join(os.fspath(out_dir), f"episode_{index:05d}.mcap")


# Per-worker state: each process builds its task once (renderer contexts are per process).
_WORKER: dict = {}


def _init_worker(task_name: str, task_options: dict) -> None:
    """Build the worker's task. In a pool worker a failure (e.g. a renderer that cannot start)
    is kept and raised by its first job, so that it reaches the parent as one error: a failing
    pool initializer only makes the pool start the worker again, forever."""
    from lgssm_ppl.plugins import TASKS

    try:
        _WORKER["task"] = TASKS.create(task_name, **task_options)
    except Exception as err:  # noqa: BLE001 - re-raised by the first job
        _WORKER["error"] = err


def _collect_one(job: tuple) -> tuple[int, str, dict]:
    index, seed, n_frames, out_dir, corruption, task_options = job
    if "error" in _WORKER:
        raise _WORKER["error"]
    task = _WORKER["task"]
    path = episode_path(out_dir, index)
    try:
        rollout = run_episode(task, ExplorationPolicy(np.random.SeedSequence([seed, 1])), n_frames,
                              path, seed, corruption, metadata={"task_options": task_options})
    except OSError as err:
        if err.filename is None:  # a full disk names no file: say which one
            raise OSError(err.errno, err.strerror, path) from None
        raise
    return index, rollout.path, rollout.sim_warnings


def _expected_record(task_name: str, n_frames: int, corruption, task_options: dict) -> dict:
    from lgssm_ppl.mcap_log import jsonable

    record = {"task": task_name, "policy": ExplorationPolicy.name, "n_frames": int(n_frames),
              "corruption": corruption.to_dict() if corruption else None,
              "task_options": task_options}
    return json.loads(json.dumps(jsonable(record)))


def _existing_episodes(out_dir: str, expected: dict, seed: int, episodes: int) -> set[int]:
    """:func:`existing_episodes` for a collection: same task, settings and seed ``seed + i``
    (logs written before task options were recorded count as collected with none)."""
    return existing_episodes(out_dir, lambda i: {**expected, "seed": seed + i}, episodes,
                             "collection", "a folder holds one task and one seed range, so "
                             "collect into another --out", defaults={"task_options": {}})


def existing_episodes(out_dir: str, expected, episodes: int, what: str, fix: str,
                      defaults: dict | None = None) -> set[int]:
    """Indices below ``episodes`` whose complete log ``out_dir/episode_NNNNN.mcap`` belongs to
    this run: its metadata holds ``expected(i)`` (a dict of JSON values; ``defaults`` stand
    in for keys an older log lacks). Any other ``*.mcap`` in ``out_dir`` (another name, or a
    log of another run) is a ``ValueError`` naming the file and the keys that differ (``what``
    names the run, ``fix`` says what to do), raised before anything is written. Leftover
    ``.part`` files (of a killed writer of this run) are removed: call it holding the folder's
    lock (:func:`lgssm_ppl._atomic.folder_lock`). A killed run resumes by skipping the indices
    returned."""
    from lgssm_ppl.mcap_log import jsonable, read_metadata

    done = set()
    for path in sorted(glob.glob(os.path.join(out_dir, "*.mcap"))):
        name = os.path.basename(path)
        index = _episode_index(name)
        if index is None:
            raise ValueError(f"{out_dir} already holds another {what}: {name} is not named "
                             f"episode_NNNNN.mcap; {fix} (or move it away)")
        meta = {**(defaults or {}), **read_metadata(path)}
        want = json.loads(json.dumps(jsonable(expected(index))))
        diff = {k: (meta.get(k), v) for k, v in want.items() if _canonical(meta.get(k)) !=
                _canonical(v)}
        if diff:
            keys = ", ".join(f"{k} {a!r} (requested {b!r})" for k, (a, b) in diff.items())
            raise ValueError(f"{out_dir} already holds another {what}: {name} {keys}; {fix} (or "
                             "remove its episodes)")
        if index < episodes:
            done.add(index)
    for part in glob.glob(os.path.join(out_dir, "*.mcap.part")):
        os.remove(part)
    return done


def _canonical(value) -> str:
    """``value`` as canonical JSON: NaN equals NaN, key order does not matter."""
    return json.dumps(value, sort_keys=True)


def _episode_index(name: str):
    stem = name[len("episode_"):-len(".mcap")] if name.startswith("episode_") else ""
    return int(stem) if stem.isdigit() else None


def collect(
    task_name: str,
    episodes: int,
    out_dir: str | os.PathLike,
    seed: int = 0,
    workers: int = 1,
    n_frames: int | None = None,
    corruption=None,
    task_options: dict | None = None,
    progress: bool = True,
) -> Sequence[str]:
    """Collect ``episodes`` exploration episodes into ``out_dir/episode_00000.mcap``, ...

    Episode ``i`` uses seed ``seed + i``, so the files do not depend on ``workers``. Workers are
    spawned processes (each with its own renderer), ``workers = 1`` runs in this process.

    A folder holds one collection: complete episodes of the same task, settings and seeds
    already in ``out_dir`` are kept and skipped (a killed collection resumes), and logs of
    another task, seed or settings are a ``ValueError``, before anything is written. The
    folder's writer lock (:func:`lgssm_ppl._atomic.folder_lock`) is held throughout, so a
    second collection (or ``control --out``) into the same folder fails at once.

    Returns:
        the episode paths, in episode order (a sequence made on demand).
    """
    from lgssm_ppl.plugins import TASKS

    if episodes < 1 or workers < 1:
        raise ValueError(f"need --episodes >= 1 and --workers >= 1, got {episodes} and {workers}")
    task_options = task_options or {}
    if n_frames is None:
        n_frames = TASKS.get(task_name).episode_length
    out_dir = os.fspath(out_dir)
    expected = _expected_record(task_name, n_frames, corruption, task_options)
    with folder_lock(out_dir):  # one writer per folder: a second collection is refused at once
        skip = _existing_episodes(out_dir, expected, seed, episodes)
        bad = _run_jobs(task_name, task_options, episodes, skip, seed, n_frames, out_dir,
                        corruption, workers, progress)
    if bad:
        warnings.warn(f"MuJoCo warnings in {len(bad)} episode(s): {dict(list(bad.items())[:5])}",
                      RuntimeWarning, stacklevel=2)
    return _Paths(out_dir, episodes)


def _run_jobs(task_name, task_options, episodes, skip, seed, n_frames, out_dir, corruption,
              workers, progress) -> dict:
    """Collect the episodes not in ``skip``; returns ``index -> MuJoCo warnings``."""
    from tqdm import tqdm

    # made lazily: a huge --episodes must not build its whole job list first
    jobs = ((i, seed + i, n_frames, out_dir, corruption, task_options)
            for i in range(episodes) if i not in skip)
    bar = tqdm(total=episodes, initial=len(skip), desc=f"collect {task_name}", unit="ep",
               disable=not progress)
    bad = {}

    def done(result):
        index, path, sim_warnings = result
        if sim_warnings:
            bad[index] = sim_warnings
        bar.update(1)

    try:
        if workers == 1:
            _init_worker(task_name, task_options)
            if "error" in _WORKER:
                raise _WORKER.pop("error")
            try:
                for job in jobs:
                    done(_collect_one(job))
            finally:
                _WORKER.pop("task").close()
        else:
            import multiprocessing as mp

            ctx = mp.get_context("spawn")
            with ctx.Pool(workers, initializer=_init_worker, initargs=(task_name, task_options)) as pool:
                # the pool would queue every job at once: hand it a bounded window at a time
                while window := list(itertools.islice(jobs, 64 * workers)):
                    for result in pool.imap_unordered(_collect_one, window, chunksize=4):
                        done(result)
    finally:
        bar.close()
    return bad


class _Paths(Sequence):
    """The episode paths of a collection, made on demand (``episodes`` may be huge)."""

    def __init__(self, out_dir: str, n: int):
        self._out_dir, self._n = out_dir, n

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(self._n))]
        if not -self._n <= i < self._n:
            raise IndexError(f"episode {i} out of range for {self._n} episodes")
        return episode_path(self._out_dir, i % self._n)
