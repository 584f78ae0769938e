"""Closed-loop control episodes and the experiment of section IV-B, run in the simulator and
logged to MCAP.

Episodes run through :func:`lgssm_ppl.rollout.run_episode` with an :class:`~lgssm_ppl.control.MPCPolicy`,
so a control log has the same schema as a collected one plus ``/latent``, ``/alpha`` and
``/mpc/plan``; each episode's metadata names the checkpoint by its SHA-256. The tracking cost
``sum_k ||q_goal - q_k||^2`` (section IV-B) is computed from the logged ground truth
(:mod:`lgssm_ppl.evaluation.control`).
"""
from __future__ import annotations

import dataclasses
import json
import os
from typing import Optional, Sequence

import numpy as np

from lgssm_ppl._atomic import atomic_write_text
from lgssm_ppl.checkpoint import file_sha256, load_checkpoint, resolve_checkpoint
from lgssm_ppl.control import MPCPolicy, catch_settings_for, goal_images, mpc_config_for
from lgssm_ppl.control_settings import (DEFAULT_CLASSES, DEFAULT_COST, DEFAULT_GOAL_FRAMES,
                                        DEFAULT_STEPS)
from lgssm_ppl.evaluation.control import control_costs, episode_summary, record_control
from lgssm_ppl.evaluation.episodes import load_episodes
from lgssm_ppl.mcap_log import PLAN_TOPIC
from lgssm_ppl.metrics import cost_spec
from lgssm_ppl.plugins import observation_task

__all__ = ["goal_state_for", "run_control", "run_control_experiment", "controlled_prediction",
           "plot_controlled_prediction"]


def _load(ckpt: str | os.PathLike, task_name: str):
    """``(model, L_train or None, meta)`` from a checkpoint trained on ``task_name``."""
    ckpt = resolve_checkpoint(ckpt)
    model, meta = load_checkpoint(ckpt)
    trained_on = _checkpoint_task(meta)
    if trained_on is not None and observation_task(trained_on) != observation_task(task_name):
        raise ValueError(f"checkpoint {os.fspath(ckpt)} was trained on task {trained_on!r}, not "
                         f"{task_name!r}; pass --task {trained_on} or another checkpoint")
    L_train = meta.get("L_train")
    return model, (None if L_train is None else float(L_train)), meta


def _create_task(name: str, model, options: Optional[dict], meta: Optional[dict] = None):
    """The task ``name`` rendering at the model's image size, with ``options``; with the
    checkpoint's ``meta``, a task whose torque range is not the training data's is an error."""
    from lgssm_ppl.plugins import TASKS

    options = dict(options or {})
    if "image_size" in options and options["image_size"] != model.config.image_size:
        raise ValueError(f"task option image_size={options['image_size']}: the model sees "
                         f"{model.config.image_size}x{model.config.image_size} frames; drop the "
                         "option (the task renders at the model's size)")
    options.pop("image_size", None)
    task = TASKS.create(name, image_size=model.config.image_size, **options)
    limit = getattr(task, "torque_limit", None)
    if meta is not None and limit is not None:
        # data recorded before the option existed was collected with the task's default
        trained = (meta.get("data") or {}).get("task_options", {}).get("torque_limit")
        default = getattr(type(task), "default_torque_limit", None)
        trained = default if trained is None else float(trained)
        if trained is not None and abs(trained - limit) > 1e-9:
            task.close()
            raise ValueError(
                f"the checkpoint was trained on data collected with torque_limit={trained:g} N m, "
                f"but this task has {limit:g} N m: the model has never seen controls beyond "
                f"±{trained:g}. Collect with the same option (lgssm collect pendulum --option "
                f"torque_limit={limit:g}) and train on it (the shipped pendulum_2nm is trained at "
                f"2 N m), or drop the option")
    return task


def _mirror_for(task, mirror: Optional[bool], offset_free: float = 0.0) -> bool:
    """``mirror``, or when it is None the task's ``control_mirror`` default (off with
    ``offset_free``, whose estimate belongs to one view)."""
    if mirror is None:
        return bool(getattr(task, "control_mirror", False)
                    and getattr(task, "mirror_symmetric", False) and not offset_free)
    return bool(mirror)


def _window_for(task, filter_window: Optional[int]) -> Optional[int]:
    """``filter_window``, or when it is None the task's ``control_filter_window`` default; 0
    is every frame (``MPCPolicy(filter_window=None)``)."""
    if filter_window is None:
        filter_window = getattr(task, "control_filter_window", None)
    if filter_window is not None and not isinstance(filter_window, bool) and \
            isinstance(filter_window, (int, np.integer)):
        if filter_window == 0:
            return None
        if filter_window < 0:
            raise ValueError(f"--filter-window: expected 0 (filter every frame) or a number of "
                             f"frames >= 1 to re-filter before each plan, got {filter_window}")
    return filter_window


def _catch_for(task, catch: Optional[bool], mpc_overrides: Optional[dict] = None):
    """The task's catch planner (:func:`~lgssm_ppl.control.catch_settings_for`) unless ``catch``
    is False, within the main planner's bounds when ``mpc_overrides`` narrow them (``--u-max``;
    its other overrides are the main planner's); ``catch=True`` on a task without one is an
    error."""
    if catch is False:
        return None
    bounds = {k: v for k, v in (mpc_overrides or {}).items() if k in ("u_min", "u_max")}
    settings = catch_settings_for(task, **bounds)
    if catch and settings is None:
        raise ValueError(f"task {task.name!r} has no catch planner (control_catch); the "
                         "pendulum swing-up has one: drop --catch")
    return settings


def _checkpoint_task(meta: dict) -> Optional[str]:
    """The task a checkpoint's run config collected its data from (``meta["config"]`` is a
    :class:`lgssm_ppl.config.RunConfig`)."""
    return getattr(getattr(meta.get("config"), "data", None), "task", None)


def goal_state_for(task, goal) -> np.ndarray:
    """A full ground-truth goal state from ``None`` (the task's default), a full state, or the
    positions only (velocities zero)."""
    if goal is None:
        return np.asarray(task.goal_state(), dtype=np.float64)
    goal = np.asarray(goal, dtype=np.float64).reshape(-1)
    dims, _ = cost_spec(task.name, task.state_names)
    n = len(task.state_names)
    if goal.shape == (n,):
        return goal
    if goal.shape == (len(dims),):
        full = np.zeros(n)
        full[dims] = goal
        return full
    raise ValueError(f"goal for task {task.name!r}: expected {n} values "
                     f"({', '.join(task.state_names)}) or {len(dims)} positions, got {goal.size}")


def _episode_metadata(policy: MPCPolicy, ckpt_hash: str, ckpt_path: str, goal: np.ndarray,
                      goal_frames: int, extra: dict) -> dict:
    return {
        "checkpoint_sha256": ckpt_hash,
        "checkpoint": os.fspath(ckpt_path),
        "use_alpha": policy.use_alpha,
        "L_train": policy.L_train,
        "history": policy.history,
        "cost": policy.cost,
        "mirror": policy.mirror,
        "filter_window": policy.filter_window,
        "catch": None if policy.catch is None else {
            "enter": policy.catch.enter, "leave": policy.catch.leave,
            "mirror": policy.catch.mirror, "filter_window": policy.catch.filter_window,
            "mpc_config": dataclasses.asdict(policy.catch.config)},
        "goal_state": goal.tolist(),
        "goal_frames": int(goal_frames),
        "z_goal": policy.z_goal.tolist(),
        "mpc_config": dataclasses.asdict(policy.config),
        "novelty": policy.model.config.novelty,
        **extra,
    }


class _Recorder:
    """Wraps a policy to keep the ``/mpc/plan`` payloads of an episode for the summary."""

    def __init__(self, policy: MPCPolicy):
        self.policy, self.name, self.plans = policy, policy.name, []

    def reset(self, task) -> None:
        self.plans = []
        self.policy.reset(task)

    def act(self, k, image_seen, clean_image):
        u, extra = self.policy.act(k, image_seen, clean_image)
        if PLAN_TOPIC in extra:
            self.plans.append(extra[PLAN_TOPIC])
        return u, extra


def _run_one(task, recorder: _Recorder, goal: np.ndarray, goal_frames: int, steps: int,
             path: str, seed: int, corruption, start_state, checkpoint: tuple[str, str],
             extra: dict) -> dict:
    """One logged episode from ``start_state`` to ``goal``; its summary row.
    ``checkpoint`` is ``(path, sha256)``, ``extra`` more metadata keys."""
    from lgssm_ppl.rollout import run_episode

    recorder.policy.set_goal(goal_images(task, goal, goal_frames))
    metadata = _episode_metadata(recorder.policy, checkpoint[1], checkpoint[0], goal,
                                 goal_frames, extra)
    # steps controls: steps + 1 frames (the last frame shows where the last control led)
    rollout = run_episode(task, recorder, steps + 1, path, seed, corruption,
                          start_state=start_state, metadata=metadata)
    return episode_summary(rollout, task, goal, recorder.plans)


def run_control(ckpt: str | os.PathLike, task_name: str, out_dir: str | os.PathLike,
                episodes: Optional[int] = None, steps: int = DEFAULT_STEPS, seed: int = 0,
                goal=None, corruption=None, use_alpha: bool = True,
                history: Optional[int] = None, cost: Optional[str] = None,
                goal_frames: int = DEFAULT_GOAL_FRAMES, mpc_overrides: Optional[dict] = None,
                task_options: Optional[dict] = None, progress: bool = True,
                offset_free: float = 0.0, mirror: Optional[bool] = None,
                filter_window: Optional[int] = None,
                catch: Optional[bool] = None) -> list[dict]:
    """Closed-loop episodes logged to ``out_dir/control/episode_NNNNN.mcap``.

    Episode ``i`` has seed ``seed + i`` (corruption schedule; random start for tasks without
    ``start_configurations()``) and, where the task has them, starts from start configuration
    ``i mod 6`` (section IV-B).

    ``history`` (frames filtered before the first plan) defaults to the task's free lead-in
    frames plus one (``pendulum_balance``: 4, so the first plan sees motion), else 1.
    ``mirror``: plan in the frames' view or their mirror image's, whichever the model explains
    better (:class:`~lgssm_ppl.control.MPCPolicy`; mirror-symmetric tasks only); default the
    task's ``control_mirror`` (``pendulum_balance``: on).
    ``filter_window``: plan from the filter over the last ``W`` frames
    (:class:`~lgssm_ppl.control.MPCPolicy`); default the task's ``control_filter_window``
    (``pendulum_swingup``: 16; others every frame); 0 is every frame.
    ``catch``: hand the plan to the task's balancing planner near the goal
    (:class:`~lgssm_ppl.control.CatchSettings`); default on where the task has one
    (``pendulum_swingup``), False off.

    Balance episodes (an upright pendulum goal) also get ``OUT/balance.png``, every episode's
    angle against time; swing-up episodes ``OUT/swingup.png``, their distance from upright. ``OUT/prediction_strip.png`` shows the first episode as the model
    predicted it (:func:`plot_controlled_prediction`).

    Returns:
        one row per episode: ``path, start, cost`` (tracking cost), ``final_error``
        (``||q_goal - q_K||``), ``plans``, ``converged`` (fraction), ``step_ms`` (median).
    """
    from tqdm import tqdm

    from lgssm_ppl.rollout import episode_path

    ckpt = resolve_checkpoint(ckpt)  # a path, or a shipped model's name
    model, L_train, ckpt_meta = _load(ckpt, task_name)
    ckpt_hash = file_sha256(ckpt)
    task = _create_task(task_name, model, task_options, ckpt_meta)
    try:
        starts = task.start_configurations() if hasattr(task, "start_configurations") else None
        if episodes is None:
            episodes = len(starts) if starts is not None else 1
        if episodes < 1 or steps < 1:
            raise ValueError(f"need episodes >= 1 and steps >= 1, got {episodes} and {steps}")
        goal = goal_state_for(task, goal)
        if history is None:
            history = int(getattr(task, "lead_in_frames", 0)) + 1
        cost = getattr(task, "control_cost", DEFAULT_COST) if cost is None else cost
        mirror = _mirror_for(task, mirror, offset_free)
        policy = MPCPolicy(model, L_train, mpc_config_for(task, **(mpc_overrides or {})),
                           use_alpha=use_alpha, history=history, cost=cost,
                           offset_free=offset_free, mirror=mirror,
                           filter_window=_window_for(task, filter_window),
                           catch=_catch_for(task, catch, mpc_overrides))
        recorder = _Recorder(policy)
        out = os.path.join(os.fspath(out_dir), "control")
        rows = []
        for i in tqdm(range(episodes), desc=f"control {task_name}", unit="ep",
                      disable=not progress):
            start = None if starts is None else starts[i % len(starts)]
            meta = {"episode": i, "trial": None if starts is None else i % len(starts),
                    "task_options": dict(task_options or {})}
            row = _run_one(task, recorder, goal, goal_frames, steps, episode_path(out, i),
                           seed + i, corruption, start, (os.fspath(ckpt), ckpt_hash), meta)
            rows.append({"episode": i, "start": None if start is None else start.tolist(), **row})
        if rows and rows[0].get("control_kind") == "swingup" and "return" in rows[0]:
            _plot_swingup(rows, task, os.path.join(os.fspath(out_dir), "swingup.png"))
        elif rows and "upright_pi6" in rows[0]:
            _plot_balance(rows, task, os.path.join(os.fspath(out_dir), "balance.png"))
        if rows and steps + 1 > history:  # the first episode as the model predicted it
            from lgssm_ppl.mcap_log import read_episode

            plot_controlled_prediction(model, read_episode(rows[0]["path"]),
                                       os.path.join(os.fspath(out_dir), "prediction_strip.png"),
                                       n_init=history,
                                       horizon=min(policy.config.horizon, steps + 1 - history),
                                       use_alpha=use_alpha)
    finally:
        task.close()
    return rows


def controlled_prediction(model, episode, n_init: int, horizon: int, use_alpha: bool = True):
    """What the model predicts of a controlled episode: frames ``1..n_init`` of the log (as the
    controller saw them, corruptions included) filtered with the controls applied between
    them, then ``horizon`` frames predicted open loop under the controls the controller went on
    to apply. For ``n_init`` the controller's history this is its first plan's view of the
    episode, with the applied controls in place of the plan.

    Returns:
        ``(truth, model_frames, alpha)``: the clean frames ``(n_init + horizon, H, W)`` in
        ``[0, 1]``; the filtered reconstructions then the predictions, same shape; the weight
        each input frame got ``(n_init,)``.
    """
    import torch

    from lgssm_ppl.evaluation.prediction import initialised_prediction

    T = n_init + horizon
    if n_init < 1 or horizon < 1 or T > episode.n_frames:
        raise ValueError(f"{episode.path}: {episode.n_frames} frames cannot hold {n_init} filtered "
                         f"+ {horizon} predicted frames (need n_init >= 1, horizon >= 1)")
    seen = torch.from_numpy(episode.images[:n_init].astype(np.float32) / 255.0)[None, :, None]
    u = torch.from_numpy(episode.actions[:T - 1].astype(np.float32))[None]
    with torch.no_grad():
        cal = getattr(model, "novelty_calibration", None)
        alpha, recon, pred = initialised_prediction(model, getattr(cal, "L_train", None), seen,
                                                    u[:, :n_init - 1], u[:, n_init - 1:],
                                                    use_alpha)
    frames = torch.cat([recon[0], pred.images[0]]).float().squeeze(-3).clamp(0, 1).numpy()
    clean = episode.images if episode.clean_images is None else episode.clean_images
    return clean[:T].astype(np.float64) / 255.0, frames.astype(np.float64), alpha[0].numpy()


def plot_controlled_prediction(model, episode, path: str, n_init: int, horizon: int,
                               use_alpha: bool = True):
    """``path``: the strip of :func:`controlled_prediction` (truth on top, the model below)."""
    from lgssm_ppl.plots import plot_prediction_strip

    truth, frames, _ = controlled_prediction(model, episode, n_init, horizon, use_alpha)
    return plot_prediction_strip(
        truth, {"model": frames}, n_init, path,
        title=f"{os.path.basename(episode.path)}: the first {n_init} frames (red) filtered, then "
              f"{horizon} predicted under the controls the MPC applied; top: what happened")


def _plot_swingup(rows: list, task, path: str) -> None:
    """``OUT/swingup.png``: every episode's distance from upright against time, and the mean
    return."""
    from lgssm_ppl.mcap_log import read_episode
    from lgssm_ppl.plots import plot_swingup

    angles = [read_episode(r["path"]).states[:, 0] for r in rows]
    plot_swingup(angles, task.control_period, path, [r["return"] for r in rows],
                 rows[0].get("physics_steps"), title=task.name)


def _plot_balance(rows: list, task, path: str) -> None:
    """``OUT/balance.png``: every episode's angle against time (read back from its log)."""
    from lgssm_ppl.mcap_log import read_episode
    from lgssm_ppl.plots import plot_balance

    angles = [read_episode(r["path"]).states[:, 0] for r in rows]
    plot_balance(angles, task.control_period, path, int(getattr(task, "lead_in_frames", 0)),
                 title=task.name)


def run_control_experiment(ckpt: str | os.PathLike, task: str = "ur10",
                           trials: Optional[np.ndarray] = None,
                           occlusion_classes: Sequence[tuple[int, int]] = DEFAULT_CLASSES,
                           repeats: int = 5, out_dir: str | os.PathLike = "logs/control_experiment",
                           seed: int = 0, steps: int = DEFAULT_STEPS, goal=None,
                           kind: str = "obstruction", history: Optional[int] = None,
                           cost: Optional[str] = None,
                           goal_frames: int = DEFAULT_GOAL_FRAMES,
                           mpc_overrides: Optional[dict] = None, progress: bool = True,
                           offset_free: float = 0.0, n_trials: int = 10,
                           task_options: Optional[dict] = None,
                           mirror: Optional[bool] = None,
                           filter_window: Optional[int] = None,
                           catch: Optional[bool] = None) -> list[dict]:
    """The ablation of section IV-B: every trial x occlusion class x repeat, with and without
    alpha, under the same seed (so the same corruption schedule and rectangles).

    Args:
        ckpt: checkpoint path (with its alpha calibration ``L_train``).
        task: task name.
        trials: start states ``(N, Ds)``; default the task's ``start_configurations()`` (the
            UR10's six), or ``n_trials`` of its ``trial_starts(n, seed)`` (``pendulum_balance``:
            recoverable starts, the lead-in before them included).
        occlusion_classes: ``(N_o, D)`` pairs: ``N_o`` occurrences of ``D`` consecutive frames.
        repeats: runs per trial and class (each a different seed).
        out_dir: MCAPs go to ``out_dir/control/trial{t}_No{N_o}_D{D}_rep{r}_{with|without}.mcap``,
            the table to ``out_dir/control/experiment.json``, the box plots (fig. 6) to
            ``out_dir/figures/tracking_costs.png`` and the report section to
            ``out_dir/results/control.json`` (``lgssm report out_dir`` renders it).
        seed: base seed; run ``(t, class, r)`` uses a seed derived from ``(seed, t, class, r)``.
        kind: corruption kind (:data:`lgssm_ppl.tasks.corruptions.KINDS`).
        task_options: options of the task (``lgssm control --option``, e.g. ``lead_in=6``).
        mirror: both controllers (with and without alpha) choose between the frames' view and
            their mirror image's (:class:`~lgssm_ppl.control.MPCPolicy`); default the task's
            ``control_mirror``.
        filter_window: both controllers plan from the filter over the last ``W`` frames;
            default the task's ``control_filter_window``, 0 every frame.
        catch: both controllers hand the plan to the task's balancing planner near the goal;
            default on where the task has one.

    Returns:
        one row per run: ``trial, N_o, D, repeat, seed, use_alpha, cost, final_error, path, ...``.
    """
    from tqdm import tqdm

    from lgssm_ppl.tasks.corruptions import Corruption

    if repeats < 1:
        raise ValueError(f"repeats: expected >= 1, got {repeats}")
    ckpt = resolve_checkpoint(ckpt)
    model, L_train, ckpt_meta = _load(ckpt, task)
    if L_train is None:
        raise ValueError(f"checkpoint {os.fspath(ckpt)} has no alpha calibration (L_train); the "
                         "experiment compares with and without alpha and needs it")
    ckpt_hash = file_sha256(ckpt)
    env = _create_task(task, model, task_options, ckpt_meta)
    out = os.path.join(os.fspath(out_dir), "control")
    rows = []
    try:
        if trials is None:
            if hasattr(env, "start_configurations"):
                trials = env.start_configurations()
            elif hasattr(env, "trial_starts"):
                trials = env.trial_starts(n_trials, seed)
            else:
                raise ValueError(
                    f"task {task!r} has neither start_configurations() nor trial_starts(n, seed): "
                    "pass trials (start states), or run the experiment on a task with them "
                    "(ur10; pendulum_balance for the pendulum)")
        trials = np.asarray(trials, float)
        if trials.ndim != 2 or trials.shape[1] != len(env.state_names):
            raise ValueError(f"trials: expected start states (N, {len(env.state_names)}), got "
                             f"{trials.shape}")
        goal = goal_state_for(env, goal)
        if history is None:  # as run_control
            history = int(getattr(env, "lead_in_frames", 0)) + 1
        config = mpc_config_for(env, **(mpc_overrides or {}))
        cost = getattr(env, "control_cost", DEFAULT_COST) if cost is None else cost
        mirror = _mirror_for(env, mirror, offset_free)
        window = _window_for(env, filter_window)
        recorders = {flag: _Recorder(MPCPolicy(model, L_train, config, use_alpha=flag,
                                               history=history, cost=cost,
                                               offset_free=offset_free, mirror=mirror,
                                               filter_window=window,
                                               catch=_catch_for(env, catch, mpc_overrides)))
                     for flag in (True, False)}
        jobs = [(t, c, r) for t in range(len(trials)) for c in range(len(occlusion_classes))
                for r in range(repeats)]
        bar = tqdm(total=2 * len(jobs), desc=f"control experiment {task}", unit="ep",
                   disable=not progress)
        for t, c, r in jobs:
            N_o, D = occlusion_classes[c]
            corruption = Corruption(kind=kind, N_o=int(N_o), D=int(D))
            run_seed = int(np.random.SeedSequence([seed, t, c, r]).generate_state(1)[0])
            for flag, recorder in recorders.items():
                label = "with" if flag else "without"
                path = os.path.join(out, f"trial{t}_No{N_o}_D{D}_rep{r}_{label}.mcap")
                meta = {"trial": t, "repeat": r, "experiment": "control",
                        "task_options": dict(task_options or {})}
                row = _run_one(env, recorder, goal, goal_frames, steps, path, run_seed,
                               corruption, trials[t], (os.fspath(ckpt), ckpt_hash), meta)
                rows.append({"trial": t, "N_o": int(N_o), "D": int(D), "repeat": r,
                             "seed": run_seed, "use_alpha": flag, **row})
                bar.update(1)
        bar.close()
    finally:
        env.close()
    _write_json(os.path.join(out, "experiment.json"), {"checkpoint_sha256": ckpt_hash,
                                                       "rows": rows})
    # the box plots and report section, from the logs as written (what `lgssm replay` reads)
    record_control(control_costs(load_episodes([r["path"] for r in rows], progress=False)),
                   out_dir)
    return rows


def _write_json(path: str, obj) -> None:
    atomic_write_text(path, json.dumps(obj, indent=1))
