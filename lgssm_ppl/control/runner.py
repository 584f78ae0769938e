"""Closed-loop control episodes and the experiment of section IV-B, run in the simulator and
logged to MCAP.

Episodes run through :func:`lgssm_ppl.rollout.run_episode` with an
:class:`~lgssm_ppl.control.policy.MPCPolicy`, so a control log has the same schema as a
collected one plus ``/latent``, ``/alpha`` and ``/mpc/plan``; each episode's metadata names the
checkpoint by its SHA-256 and holds the controller's settings (``control``). The tracking cost
``sum_k ||q_goal - q_k||^2`` (section IV-B) is computed from the logged ground truth
(:mod:`lgssm_ppl.evaluation.control`). One writer per output folder
(:func:`lgssm_ppl._atomic.folder_lock`).
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any, Mapping, Optional

import numpy as np
from tqdm import tqdm

from lgssm_ppl._atomic import atomic_write_text, folder_lock
from lgssm_ppl.checkpoint import file_sha256, load_checkpoint, resolve_checkpoint
from lgssm_ppl.control.config import (DEFAULT_CLASSES, DEFAULT_STEPS, ControlConfig,
                                      control_recipe)
from lgssm_ppl.control.policy import MPCPolicy
from lgssm_ppl.evaluation.control import (control_costs, episode_summary, plot_control_episodes,
                                          plot_controlled_prediction, record_control)
from lgssm_ppl.evaluation.episodes import load_episodes
from lgssm_ppl.mcap_log import PLAN_TOPIC, REWARD_TOPIC, read_episode
from lgssm_ppl.metrics import cost_spec
from lgssm_ppl.plugins import TASKS, observation_task
from lgssm_ppl.rollout import episode_path, existing_episodes, run_episode
from lgssm_ppl.tasks.corruptions import Corruption

__all__ = ["RunSpec", "ExperimentSpec", "goal_state_for", "goal_images", "run_control",
           "run_control_experiment"]


@dataclass(frozen=True)
class RunSpec:
    """What a control run does, apart from the controller's settings (``ControlConfig``).

    Attributes:
        checkpoint: a checkpoint path, or a shipped model's name.
        task: the task to run (its control recipe gives the default settings).
        out_dir: logs go to ``out_dir/control``, figures to ``out_dir``.
        episodes: episodes of :func:`run_control` (default: one per start configuration, or 1).
        steps: control steps per episode.
        seed: seed of episode 0 (episode ``i`` has ``seed + i``); the experiment's base seed.
        goal: the goal state or its positions (default: the task's ``goal_state()``).
        corruption: a :class:`~lgssm_ppl.tasks.corruptions.Corruption` of the frames seen.
        use_alpha: weigh frames by eq. 13 (:func:`run_control`; the experiment runs both).
        task_options: options of the task (``lead_in=6``, ``torque_limit=2``).
        progress: show a progress bar.
    """

    checkpoint: Any
    task: str
    out_dir: Any
    episodes: Optional[int] = None
    steps: int = DEFAULT_STEPS
    seed: int = 0
    goal: Optional[tuple] = None
    corruption: Optional[Corruption] = None
    use_alpha: bool = True
    task_options: Mapping = field(default_factory=dict)
    progress: bool = True


@dataclass(frozen=True)
class ExperimentSpec:
    """The ablation of section IV-B: every trial x occlusion class x repeat, with and without
    alpha under one seed.

    Attributes:
        trials: start states ``(N, Ds)``; default the task's ``start_configurations()`` (the
            UR10's six), or ``n_trials`` of its ``trial_starts(n, seed)``.
        n_trials: see ``trials``.
        classes: ``(N_o, D)`` pairs: ``N_o`` occurrences of ``D`` consecutive frames.
        repeats: runs per trial and class (each a different seed).
        kind: corruption kind (:data:`lgssm_ppl.tasks.corruptions.KINDS`).
    """

    trials: Optional[np.ndarray] = None
    n_trials: int = 10
    classes: tuple = DEFAULT_CLASSES
    repeats: int = 5
    kind: str = "obstruction"


def _load(ckpt, task_name: str):
    """``(model, L_train or None, meta)`` from a checkpoint trained on ``task_name``."""
    model, meta = load_checkpoint(ckpt)
    trained_on = getattr(getattr(meta.get("config"), "data", None), "task", None)
    if trained_on is not None and observation_task(trained_on) != observation_task(task_name):
        raise ValueError(f"checkpoint {os.fspath(ckpt)} was trained on task {trained_on!r}, not "
                         f"{task_name!r}; pass --task {trained_on} or another checkpoint")
    L_train = meta.get("L_train")
    return model, (None if L_train is None else float(L_train)), meta


def _create_task(name: str, model, options: Mapping, meta: dict):
    """The task ``name`` rendering at the model's image size, with ``options``; a task whose
    torque range is not the training data's is an error."""
    options = dict(options)
    if "image_size" in options and options["image_size"] != model.config.image_size:
        raise ValueError(f"task option image_size={options['image_size']}: the model sees "
                         f"{model.config.image_size}x{model.config.image_size} frames; drop the "
                         "option (the task renders at the model's size)")
    options.pop("image_size", None)
    task = TASKS.create(name, image_size=model.config.image_size, **options)
    limit = task.torque_limit
    if limit is not None:
        # data collected without the option has the task's own bound (the class's)
        trained = (meta.get("data") or {}).get("task_options", {}).get("torque_limit")
        trained = type(task).torque_limit if trained is None else float(trained)
        if trained is not None and abs(trained - limit) > 1e-9:
            task.close()
            raise ValueError(
                f"the checkpoint was trained on data collected with torque_limit={trained:g}, "
                f"but this task has {limit:g}: the model has never seen controls beyond "
                f"±{trained:g}. Collect with the same option (lgssm collect "
                f"{observation_task(name)} --option torque_limit={limit:g}) and train on it, "
                f"or drop the option")
    return task


def goal_state_for(task, goal) -> np.ndarray:
    """A full ground-truth goal state from ``None`` (the task's default), a full state, or the
    positions only (velocities zero)."""
    if goal is None:
        return np.asarray(task.goal_state(), dtype=np.float64)
    goal = np.asarray(goal, dtype=np.float64).reshape(-1)
    dims, _ = cost_spec([c.to_dict() for c in task.coordinates])
    n = len(task.state_names)
    if goal.shape == (n,):
        return goal
    if goal.shape == (len(dims),):
        full = np.zeros(n)
        full[dims] = goal
        return full
    raise ValueError(f"goal for task {task.name!r}: expected {n} values "
                     f"({', '.join(task.state_names)}) or {len(dims)} positions, got {goal.size}")


def goal_images(task, goal_state: np.ndarray, frames: int) -> np.ndarray:
    """The goal window: the task rendered at ``goal_state``, ``frames`` times (float32
    ``(frames, C, H, W)``). Resets the task to ``goal_state``; call before an episode starts."""
    if frames < 1:
        raise ValueError(f"goal frames: expected >= 1, got {frames}")
    task.reset(state=np.asarray(goal_state, dtype=np.float64))
    # The scene is static at rest, so one render serves the whole window.
    return np.repeat(task.observe()[None], frames, axis=0)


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


class _Session:
    """A loaded checkpoint, its task and the resolved settings of one run."""

    def __init__(self, spec: RunSpec, config: Optional[ControlConfig]):
        self.spec = spec
        self.ckpt = resolve_checkpoint(spec.checkpoint)  # a path, or a shipped model's name
        self.model, self.L_train, meta = _load(self.ckpt, spec.task)
        self.sha256 = file_sha256(self.ckpt)
        self.task = _create_task(spec.task, self.model, spec.task_options, meta)
        try:
            config = control_recipe(spec.task) if config is None else config
            self.config = config.for_task(self.task)
            self.goal = goal_state_for(self.task, spec.goal)
        except BaseException:
            self.task.close()
            raise

    def policy(self, use_alpha: bool) -> _Recorder:
        return _Recorder(MPCPolicy(self.model, self.L_train, self.config, use_alpha=use_alpha))

    def expected(self, recorder: _Recorder, seed: int, corruption, start) -> dict:
        """What the log of this run's episode from ``start`` with ``seed`` records: a log in
        the output folder that differs is another run's (:func:`run_control` refuses it)."""
        return {"task": self.task.name, "seed": int(seed), "policy": recorder.name,
                "corruption": corruption.to_dict() if corruption else None,
                "n_frames": self.spec.steps + 1, "checkpoint_sha256": self.sha256,
                "use_alpha": recorder.policy.use_alpha, "L_train": self.L_train,
                "control": self.config.to_dict(), "goal_state": self.goal.tolist(),
                "task_options": dict(self.spec.task_options),
                "start_state": None if start is None else np.asarray(start).tolist()}

    def logged_row(self, path: str) -> dict:
        """The summary row of a finished episode, from its log (a resumed run keeps it)."""
        ep = read_episode(path)
        rewards = [p["reward"] for _, p in ep.topics.get(REWARD_TOPIC, [])]
        logged = SimpleNamespace(path=path, states=ep.states,
                                 rewards=np.array(rewards) if len(rewards) == ep.n_frames - 1
                                 and rewards else None)
        return episode_summary(logged, self.task, self.goal,
                               [p for _, p in ep.topics.get(PLAN_TOPIC, [])])

    def episode(self, recorder: _Recorder, path: str, seed: int, corruption, start,
                extra: dict) -> dict:
        """One logged episode from ``start``; its summary row."""
        recorder.policy.set_goal(goal_images(self.task, self.goal, self.config.goal_frames))
        metadata = {"checkpoint_sha256": self.sha256, "checkpoint": os.fspath(self.ckpt),
                    "use_alpha": recorder.policy.use_alpha, "L_train": self.L_train,
                    "goal_state": self.goal.tolist(), "z_goal": recorder.policy.z_goal.tolist(),
                    "control": self.config.to_dict(), "novelty": self.model.config.novelty,
                    "task_options": dict(self.spec.task_options), **extra}
        # steps controls: steps + 1 frames (the last frame shows where the last control led)
        rollout = run_episode(self.task, recorder, self.spec.steps + 1, path, seed, corruption,
                              start_state=start, metadata=metadata)
        return episode_summary(rollout, self.task, self.goal, recorder.plans)


def run_control(spec: RunSpec, config: Optional[ControlConfig] = None) -> list[dict]:
    """Closed-loop episodes logged to ``out_dir/control/episode_NNNNN.mcap``.

    Episode ``i`` has seed ``seed + i`` (corruption schedule; random start for tasks without
    ``start_configurations()``) and, where the task has them, starts from start configuration
    ``i mod 6`` (section IV-B). ``config`` defaults to the task's control recipe. Balance
    episodes also get ``OUT/balance.png``, swing-up episodes ``OUT/swingup.png``;
    ``OUT/prediction_strip.png`` shows the first episode as the model predicted it.

    Returns:
        one row per episode: ``path, start, cost`` (tracking cost), ``final_error``
        (``||q_goal - q_K||``), ``plans``, ``converged`` (fraction), ``step_ms`` (median), ...
    """
    s = _Session(spec, config)
    out_dir = os.fspath(spec.out_dir)
    try:
        starts = s.task.start_configurations()
        episodes = spec.episodes
        if episodes is None:
            episodes = len(starts) if starts is not None else 1
        if episodes < 1 or spec.steps < 1:
            raise ValueError(f"need episodes >= 1 and steps >= 1, got {episodes} and "
                             f"{spec.steps}")
        recorder = s.policy(spec.use_alpha)
        rows = []
        def start_of(i):
            return None if starts is None else starts[i % len(starts)]

        with folder_lock(os.path.join(out_dir, "control")) as out:
            # a folder holds one run: this run's finished episodes are kept (a killed run
            # resumes), another run's logs are refused before anything is written
            done = existing_episodes(
                os.fspath(out), lambda i: s.expected(recorder, spec.seed + i, spec.corruption,
                                                     start_of(i)),
                episodes, "control run", "a folder holds one run, so control into another --out")
            for i in tqdm(range(episodes), desc=f"control {spec.task}", unit="ep",
                          disable=not spec.progress):
                start = start_of(i)
                meta = {"episode": i, "trial": None if starts is None else i % len(starts)}
                row = s.logged_row(episode_path(out, i)) if i in done else s.episode(
                    recorder, episode_path(out, i), spec.seed + i, spec.corruption, start, meta)
                rows.append({"episode": i, "start": None if start is None else start.tolist(),
                             **row})
        history = s.config.history
        plot_control_episodes(rows, s.task, s.goal, out_dir)
        if rows and spec.steps + 1 > history:  # the first episode as the model predicted it
            plot_controlled_prediction(s.model, read_episode(rows[0]["path"]),
                                       os.path.join(out_dir, "prediction_strip.png"),
                                       n_init=history,
                                       horizon=min(s.config.planner.horizon,
                                                   spec.steps + 1 - history),
                                       use_alpha=spec.use_alpha)
    finally:
        s.task.close()
    return rows


def _trials(env, experiment: ExperimentSpec, seed: int) -> np.ndarray:
    trials = experiment.trials
    if trials is None:
        trials = env.start_configurations()
    if trials is None:  # Task.trial_starts: an error naming the task where it has none
        trials = env.trial_starts(experiment.n_trials, seed)
    trials = np.asarray(trials, float)
    if trials.ndim != 2 or trials.shape[1] != len(env.state_names):
        raise ValueError(f"trials: expected start states (N, {len(env.state_names)}), got "
                         f"{trials.shape}")
    return trials


def run_control_experiment(spec: RunSpec, experiment: ExperimentSpec = ExperimentSpec(),
                           config: Optional[ControlConfig] = None) -> list[dict]:
    """The ablation of section IV-B (:class:`ExperimentSpec`): both controllers (with and
    without alpha) under the same seed, so the same corruption schedule and rectangles.

    Run ``(t, class, r)`` uses a seed derived from ``(spec.seed, t, class, r)``; its log is
    ``out_dir/control/trial{t}_No{N_o}_D{D}_rep{r}_{with|without}.mcap``. The table goes to
    ``out_dir/control/experiment.json``, the box plots (fig. 6) to
    ``out_dir/figures/tracking_costs.png`` and the report section to
    ``out_dir/results/control.json`` (``lgssm report out_dir`` renders it).

    Returns:
        one row per run: ``trial, N_o, D, repeat, seed, use_alpha, cost, final_error, path, ...``.
    """
    if experiment.repeats < 1:
        raise ValueError(f"repeats: expected >= 1, got {experiment.repeats}")
    s = _Session(spec, config)
    rows = []
    try:
        if s.L_train is None:
            raise ValueError(f"checkpoint {os.fspath(s.ckpt)} has no alpha calibration "
                             "(L_train); the experiment compares with and without alpha and "
                             "needs it")
        trials = _trials(s.task, experiment, spec.seed)
        recorders = {flag: s.policy(flag) for flag in (True, False)}
        classes = experiment.classes
        jobs = [(t, c, r) for t in range(len(trials)) for c in range(len(classes))
                for r in range(experiment.repeats)]
        bar = tqdm(total=2 * len(jobs), desc=f"control experiment {spec.task}", unit="ep",
                   disable=not spec.progress)
        with folder_lock(os.path.join(os.fspath(spec.out_dir), "control")) as out:
            for t, c, r in jobs:
                N_o, D = classes[c]
                corruption = Corruption(kind=experiment.kind, N_o=int(N_o), D=int(D))
                run_seed = int(np.random.SeedSequence([spec.seed, t, c, r]).generate_state(1)[0])
                for flag, recorder in recorders.items():
                    label = "with" if flag else "without"
                    path = os.path.join(out, f"trial{t}_No{N_o}_D{D}_rep{r}_{label}.mcap")
                    meta = {"trial": t, "repeat": r, "experiment": "control"}
                    row = s.episode(recorder, path, run_seed, corruption, trials[t], meta)
                    rows.append({"trial": t, "N_o": int(N_o), "D": int(D), "repeat": r,
                                 "seed": run_seed, "use_alpha": flag, **row})
                    bar.update(1)
            bar.close()
            atomic_write_text(os.path.join(out, "experiment.json"),
                              json.dumps({"checkpoint_sha256": s.sha256, "rows": rows}, indent=1))
    finally:
        s.task.close()
    # the box plots and report section, from the logs as written (what `lgssm replay` reads)
    record_control(control_costs(load_episodes([r["path"] for r in rows], progress=False)),
                   spec.out_dir)
    return rows
