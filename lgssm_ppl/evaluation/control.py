"""Scoring closed-loop control (section IV-B): tracking costs from logged ground truth, per run and
per occlusion class; the box plots and report section; the figures of a run's episodes and what
the model predicted of the first.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np

from lgssm_ppl import plots
from lgssm_ppl.evaluation.prediction import initialised_prediction
from lgssm_ppl.mcap_log import read_episode
from lgssm_ppl.metrics import cost_spec, tracking_cost
from lgssm_ppl.report import write_section
from lgssm_ppl.tasks.base import logged_coordinates

__all__ = ["goal_state_of", "tracking_cost_from_log", "episode_summary", "control_costs",
           "record_control", "controlled_prediction", "plot_controlled_prediction",
           "plot_control_episodes"]


def goal_state_of(metadata: dict):
    """The ground-truth goal state a control log's metadata records (``None`` for other logs)."""
    goal = metadata.get("goal_state")
    return None if goal is None else np.asarray(goal, dtype=np.float64)


def tracking_cost_from_log(episode) -> float | None:
    """``Σ_k ||q_goal - q_k||²`` over the logged frames (section IV-B), ``None`` without a goal.

    ``q`` are the position entries of ``/state`` (:func:`lgssm_ppl.metrics.cost_spec` of
    :func:`~lgssm_ppl.tasks.base.logged_coordinates`), wrapped angles compared the short way
    round, exactly as the control run scored itself.
    """
    goal = goal_state_of(episode.metadata)
    if goal is None:
        return None
    dims, periodic = cost_spec([c.to_dict() for c in logged_coordinates(episode.metadata)])
    return float(tracking_cost(episode.states, goal, dims, periodic))


def episode_summary(rollout, task, goal: np.ndarray, plans: Sequence[dict]) -> dict:
    """The row ``lgssm control`` prints for one closed-loop episode: its tracking cost, the cost of
    holding the start (the reference a controller must beat), the final and closest distances to
    the goal, and the plans' convergence and median step time (``plans``: its ``/mpc/plan``
    payloads)."""
    dims, periodic = cost_spec([c.to_dict() for c in task.coordinates])
    lead_in = int(task.lead_in_frames)
    report = task.control
    # the upright measures: on a task with a pole's angle, controlled to its own goal
    at_goal = np.allclose(goal, task.goal_state())
    converged = [p["converged"] for p in plans]
    states = np.asarray(rollout.states)
    # per-frame distances ||q_g - q_k||, as tracking_cost measures them
    errors = np.sqrt(tracking_cost(states[:, None], goal, dims, periodic))
    # the reference a controller must beat: the cost of holding the start for every frame
    hold = np.repeat(states[:1], len(states), axis=0)
    return {
        "path": rollout.path,
        # the units of q's entries (the tracking cost sums their squares)
        "position_units": [task.coordinates[i].unit for i in dims],
        "cost": float(tracking_cost(states, goal, dims, periodic)),
        "hold_cost": float(tracking_cost(hold, goal, dims, periodic)),
        "final_error": float(errors[-1]),
        "closest_error": float(errors.min()),
        "closest_step": int(errors.argmin()),
        "plans": len(plans),
        "converged": float(np.mean(converged)) if converged else float("nan"),
        "step_ms": float(np.median([p["timing_ms"]["step"] for p in plans])) if plans else
        float("nan"),
        # the task's ControlReport kind: "balance", "swingup", "reach" or None
        "control_kind": report.kind,
        # the return where the task has a reward (summed over the simulator steps), and the
        # most an episode can score (one per simulator step)
        **({} if rollout.rewards is None else
           {"return": float(np.sum(rollout.rewards)), "reward_label": report.reward,
            "return_max": int(len(rollout.rewards) * task.substeps)}),
        # reaching the goal from a start no controller can recover is infeasible, not a
        # controller's failure (Task.recoverable: None where the task cannot tell); judged
        # where control starts: after the task's free lead-in frames, if any
        "start_recoverable": (_optional_bool(task.recoverable(states[min(lead_in, len(states) - 1)]))
                              if at_goal else None),
        **(_balance_row(states, lead_in, *_angle_of(task, goal))
           if report.angle is not None and at_goal else {}),
    }


def _optional_bool(value) -> bool | None:
    return None if value is None else bool(value)


def _angle_of(task, goal: np.ndarray) -> tuple[int, float, str]:
    """``(index, goal value, name)`` of the task's ``ControlReport.angle`` in its state."""
    i = task.state_names.index(task.control.angle)
    return i, float(goal[i]), task.control.angle


def _off_goal(angles: np.ndarray, goal: float) -> np.ndarray:
    """``angles - goal`` wrapped to [-pi, pi); values already inside are kept as they are."""
    d = np.asarray(angles, dtype=np.float64) - goal
    return np.where((d < -np.pi) | (d >= np.pi), (d + np.pi) % (2.0 * np.pi) - np.pi, d)


def _share(mask: np.ndarray) -> float:
    return float(mask.mean()) if mask.size else float("nan")


def _balance_row(states: np.ndarray, lead_in: int, index: int, goal: float, name: str) -> dict:
    """Upright balance measures of an episode of a task with a pole's angle (entry ``index``
    of the state, upright at ``goal``; the anchors' and dm-control's): the share of frames
    with |theta| <= pi/6 (PC3/PCC) and within 8 degrees (over every frame, and as
    ``controlled_*`` over the frames after the ``lead_in`` free ones), dm-control's reward (1
    per frame within 8 degrees, summed), and whether the pole fell (|theta| > pi/2 after the
    lead-in)."""
    theta = np.abs(_off_goal(np.asarray(states)[:, index], goal))
    within8 = theta <= np.radians(8.0)
    controlled = theta[lead_in:]  # the frames after the free lead-in: what the controller did
    return {"upright_pi6": float((theta <= np.pi / 6).mean()), "upright_8deg": float(within8.mean()),
            # nan for an episode that ends inside its lead-in (nothing was controlled)
            "controlled_pi6": _share(controlled <= np.pi / 6),
            "controlled_8deg": _share(controlled <= np.radians(8.0)), "lead_in": int(lead_in),
            "reward": float(within8.sum()), "fell": bool((theta[lead_in:] > np.pi / 2).any()),
            "frames": int(theta.size), "angle": name}


def control_costs(episodes: Sequence) -> dict:
    """Tracking costs of closed-loop control logs (section IV-B), from the logged ground truth.

    Args:
        episodes: control-log :class:`~lgssm_ppl.mcap_log.Episode` s (metadata with
            ``goal_state``, ``use_alpha``, ``trial`` and the ``corruption`` schedule).

    Returns:
        ``(trial, "N_o=…, D=…", use_alpha) -> [cost, ...]`` over the repeats.
    """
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


def record_control(costs: dict, run_dir, order: int = 40):
    """Draw the tracking-cost box plots and write the ``control`` report section."""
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
        text="Cumulative squared tracking error of the logged ground-truth positions (the "
             "task's position coordinates, wrapped angles the short way round), per occlusion "
             "class, with and without α under the same seeds.",
        tables=[{"caption": "Tracking cost per occlusion class", "columns":
                 ["occlusion class", "runs", "with α mean", "with α sd", "without α mean", "without α sd",
                  "with α lower"], "rows": rows}],
        figures=[{"path": "figures/tracking_costs.png", "caption": "Tracking costs (cf. fig. 6)"}],
        data={"costs": [[t, c, a, v] for (t, c, a), v in costs.items()]})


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
    import torch  # on use only: the scoring above runs without it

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
    truth, frames, _ = controlled_prediction(model, episode, n_init, horizon, use_alpha)
    return plots.plot_prediction_strip(
        truth, {"model": frames}, n_init, path,
        title=f"{os.path.basename(episode.path)}: the first {n_init} frames (red) filtered, then "
              f"{horizon} predicted under the controls the MPC applied; top: what happened")


def plot_control_episodes(rows: Sequence[dict], task, goal: np.ndarray, out_dir) -> None:
    """``out_dir/swingup.png`` (every swing-up episode's distance from upright against time,
    and the mean return) or ``out_dir/balance.png`` (every balance episode's angle off the
    goal's), read back from the logs; nothing for a task without a pole's angle
    (``ControlReport.angle``)."""
    if not rows or "upright_pi6" not in rows[0]:
        return
    index, upright, name = _angle_of(task, goal)
    angles = lambda: [_off_goal(read_episode(r["path"]).states[:, index], upright)  # noqa: E731
                      for r in rows]
    if rows[0].get("control_kind") == "swingup" and "return" in rows[0]:
        plots.plot_swingup(angles(), task.control_period, os.path.join(out_dir, "swingup.png"),
                           [r["return"] for r in rows], rows[0].get("return_max"),
                           title=task.name, angle=name)
    else:
        plots.plot_balance(angles(), task.control_period, os.path.join(out_dir, "balance.png"),
                           int(task.lead_in_frames), title=task.name, angle=name)
