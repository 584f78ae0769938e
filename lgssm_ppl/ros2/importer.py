"""``lgssm import``: a ROS 2 recording as episode logs that ``lgssm train`` reads.

1. **Topics.** The image topic (``sensor_msgs/msg/Image`` or ``CompressedImage``), the action
   topic (a command, :data:`lgssm_ppl.ros2.messages.ACTION_TYPES`) and, for evaluation, a
   ``sensor_msgs/msg/JointState`` state topic. Every time is the bag's receive (log) time, one
   clock for all topics.
2. **Segments.** The recording is split wherever two consecutive frames are more than
   ``max_gap`` seconds apart (default: two control periods).
3. **Resampling.** Each segment is sampled every ``period`` seconds from its first frame. Grid
   time ``t_k`` takes the frame nearest to it and the state message nearest to it. The action
   ``u_k`` (from ``x_k`` to ``x_{k+1}``) is the command in effect at ``t_k + period / 2``: the
   latest command received by then, held until the next one (a command sent just after a frame
   acts on the interval that follows it). Grid times before the first command are dropped.
4. **Episodes.** Each segment is cut into episodes of ``frames`` frames (a training folder's
   episodes share one length); a remainder shorter than that is dropped and counted.
5. **Frames** are cropped, grayed and resized (:mod:`lgssm_ppl.ros2.messages`) and written
   with the episode writer ``lgssm collect`` uses, one ``episode_NNNNN.mcap`` each (seed =
   index, policy ``recorded``), under the folder's writer lock. ``action_low`` and
   ``action_high`` are the smallest and largest command values in the bag; ``state_coordinates``
   name the state's entries. The metadata's ``source`` records the bag, topics, period, crop
   and the spread of frame gaps.

The episodes' task is ``settings.task`` (default ``ros2``), a name no built-in task has:
a model trained on them says so (``data.task=ros2``), and is never mistaken for one of a
simulated task.
"""
from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Sequence

import numpy as np

from lgssm_ppl._atomic import folder_lock
from lgssm_ppl.mcap_log import ACTION_TOPIC, IMAGE_TOPIC, STATE_TOPIC, EpisodeWriter
from lgssm_ppl.ros2 import messages as M
from lgssm_ppl.ros2.bag import Bag

__all__ = ["ImportSettings", "Resampled", "resample", "gap_spread", "import_bag"]


def _fail(ok: bool, message: str) -> None:
    if not ok:
        raise ValueError(message)


@dataclasses.dataclass(frozen=True)
class ImportSettings:
    """What ``lgssm import`` reads and how (each field is an option of the command)."""

    image_topic: str
    action_topic: str
    period: float
    state_topic: str | None = None
    image_size: int = 64
    max_gap: float | None = None  # None: 2 * period
    frames: int = 32
    crop: tuple[int, int, int, int] | None = None
    action_field: str = "auto"
    action_joints: tuple[str, ...] = ()
    state_joints: tuple[str, ...] = ()
    depth_max: float | None = None
    task: str = "ros2"
    state_unit: str = "rad"

    def __post_init__(self):
        _fail(np.isfinite(self.period) and self.period > 0,
              f"--period must be a positive number of seconds, got {self.period}")
        _fail(self.image_size >= 8, f"--image-size must be >= 8, got {self.image_size}")
        _fail(self.frames >= 2, f"--frames must be >= 2 (an episode has a first and a next "
                                f"frame), got {self.frames}")
        _fail(self.max_gap is None or self.max_gap >= self.period,
              f"--max-gap must be at least --period ({self.period} s), got {self.max_gap}")
        _fail(self.crop is None or (len(self.crop) == 4 and min(self.crop[2:]) >= 1
                                    and min(self.crop[:2]) >= 0),
              f"--crop expects X,Y,W,H in pixels (W, H >= 1), got {self.crop}")
        _fail(self.action_field in M.ACTION_FIELDS,
              f"--action-field must be one of {', '.join(M.ACTION_FIELDS)}, got {self.action_field!r}")
        _fail(self.depth_max is None or self.depth_max > 0,
              f"--depth-max must be > 0, got {self.depth_max}")
        _fail(bool(self.state_unit.strip()), "--state-unit must name a unit, e.g. rad or m")
        _fail(bool(self.task) and "/" not in self.task and not self.task.startswith("."),
              f"--task must be a name (no '/'), got {self.task!r}")

    @property
    def gap_limit(self) -> float:
        return 2.0 * self.period if self.max_gap is None else float(self.max_gap)


@dataclasses.dataclass
class Resampled:
    """The control-period grid of a recording, cut into episodes.

    Attributes:
        episodes: per episode, ``(image index, action index, state index)`` int arrays of its
            ``frames`` grid times (indices into the topics' messages in receive order; the last
            frame's action index is unused; state indices are ``-1`` without a state topic),
            its grid times in ns and its segment number.
        stats: the spread of frame gaps and what the resampling did (JSON values).
    """

    episodes: list[dict]
    stats: dict


def gap_spread(times_ns: np.ndarray) -> dict:
    """Spread of the gaps between consecutive times, in seconds."""
    gaps = np.diff(np.asarray(times_ns, np.int64)) * 1e-9
    if gaps.size == 0:
        return {"n": 0}
    q = np.quantile(gaps, [0.0, 0.05, 0.5, 0.95, 1.0])
    return {"n": int(gaps.size), "min": float(q[0]), "p05": float(q[1]), "median": float(q[2]),
            "p95": float(q[3]), "max": float(q[4]), "mean": float(gaps.mean()),
            "std": float(gaps.std())}


def _nearest(times: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Index of the time in sorted ``times`` nearest to each of ``at``."""
    right = np.clip(np.searchsorted(times, at), 1, len(times) - 1) if len(times) > 1 else np.zeros(len(at), int)
    if len(times) == 1:
        return right
    left = right - 1
    return np.where(np.abs(times[left] - at) <= np.abs(times[right] - at), left, right)


def resample(image_t: np.ndarray, action_t: np.ndarray, state_t: np.ndarray | None,
             settings: ImportSettings) -> Resampled:
    """The grid of the module docstring over sorted receive times (ns) of each topic."""
    period_ns = int(round(settings.period * 1e9))
    limit_ns = settings.gap_limit * 1e9
    image_t, action_t = np.asarray(image_t, np.int64), np.asarray(action_t, np.int64)
    cuts = np.flatnonzero(np.diff(image_t) > limit_ns) + 1
    bounds = list(zip(np.r_[0, cuts], np.r_[cuts, len(image_t)]))
    episodes, grid_points, offsets, state_offsets, dropped_start, remainder = [], 0, [], [], 0, 0
    used = np.zeros(len(image_t), bool)
    for segment, (a, b) in enumerate(bounds):
        grid = np.arange(image_t[a], image_t[b - 1] + 1, period_ns, dtype=np.int64)
        act = np.searchsorted(action_t, grid + period_ns // 2, side="right") - 1
        keep = act >= 0
        dropped_start += int((~keep).sum())
        grid, act = grid[keep], act[keep]
        grid_points += len(grid)
        img = a + _nearest(image_t[a:b], grid)
        st = _nearest(state_t, grid) if state_t is not None else np.full(len(grid), -1)
        n = len(grid) // settings.frames
        remainder += len(grid) - n * settings.frames
        for e in range(n):
            s = slice(e * settings.frames, (e + 1) * settings.frames)
            episodes.append({"image": img[s], "action": act[s], "state": st[s], "times": grid[s],
                             "segment": segment})
            used[img[s]] = True
            offsets.append(np.abs(image_t[img[s]] - grid[s]))
            if state_t is not None:
                state_offsets.append(np.abs(state_t[st[s]] - grid[s]))
    offset = np.concatenate(offsets) if offsets else np.zeros(0)
    state_offset = np.concatenate(state_offsets) if state_offsets else np.zeros(0)
    held = _held_ages(episodes, action_t, period_ns)
    stats = {
        "frame_gaps_s": gap_spread(image_t),
        "frames_in_bag": int(len(image_t)),
        "segments": len(bounds),
        "grid_points": grid_points,
        "dropped_before_first_action": dropped_start,
        "dropped_remainder": remainder,
        "frames_used": int(used.sum()),
        "frame_offset_max_s": float(offset.max() * 1e-9) if offset.size else 0.0,
        "frame_offset_mean_s": float(offset.mean() * 1e-9) if offset.size else 0.0,
        "state_offset_max_s": float(state_offset.max() * 1e-9) if state_offset.size else None,
        "action_gaps_s": gap_spread(action_t),
        "action_held_max_s": held,
    }
    return Resampled(episodes, stats)


def _held_ages(episodes: list[dict], action_t: np.ndarray, period_ns: int) -> float:
    """The longest time a command was held at an interval's midpoint (s)."""
    ages = [(ep["times"][:-1] + period_ns // 2 - action_t[ep["action"][:-1]]).max()
            for ep in episodes if len(ep["times"]) > 1]
    return float(max(ages) * 1e-9) if ages else 0.0


def _read_commands(bag: Bag, settings: ImportSettings, msgtype: str):
    """``(times, (N, Du) actions, names)`` of the action topic."""
    times, values, names = [], [], None
    for t, msg in bag.messages(settings.action_topic):
        u = M.action(msg, msgtype, settings.action_field, settings.action_joints)
        if names is None:
            names = M.action_names(msg, msgtype, settings.action_field, settings.action_joints, u.size)
        if values and u.shape != values[0].shape:
            raise ValueError(f"--action-topic {settings.action_topic}: a message at {t} ns carries "
                             f"{u.size} values where the first carried {values[0].size}; pick "
                             "joints with --action-joints")
        times.append(t)
        values.append(u)
    if not values or values[0].size == 0:
        what = "no messages" if not values else f"no {settings.action_field} values"
        raise ValueError(f"--action-topic {settings.action_topic}: the bag holds {what} there, so "
                         "it has no actions to train on; name the topic of the commands sent to "
                         "the robot (or the --action-field they fill)")
    u = np.stack(values)
    if not np.isfinite(u).all():
        raise ValueError(f"--action-topic {settings.action_topic}: "
                         f"{int((~np.isfinite(u).all(1)).sum())} commands hold NaN or inf")
    return _sorted(np.asarray(times, np.int64), u) + (names,)


def _sorted(times: np.ndarray, values: np.ndarray):
    order = np.argsort(times, kind="stable")
    return times[order], values[order]


def _read_states(bag: Bag, settings: ImportSettings):
    """``(times, (N, Ds) states, coordinates)`` of the state topic, or ``(None, (0, 0), [])``."""
    if settings.state_topic is None:
        return None, np.zeros((0, 0)), []
    times, values, coords = [], [], None
    for t, msg in bag.messages(settings.state_topic):
        s = M.state(msg, settings.state_joints)
        if coords is None:
            coords = M.state_coordinates(msg, settings.state_joints, settings.state_unit)
        if s.size != len(coords):
            raise ValueError(f"--state-topic {settings.state_topic}: a message at {t} ns has "
                             f"{s.size} values where the first had {len(coords)}; pick joints "
                             "with --state-joints")
        times.append(t)
        values.append(s)
    if not values:
        raise ValueError(f"--state-topic {settings.state_topic}: the bag holds no messages there")
    return _sorted(np.asarray(times, np.int64), np.stack(values)) + (coords,)


def _read_frames(bag: Bag, settings: ImportSettings, msgtype: str, order: np.ndarray,
                 wanted: np.ndarray) -> tuple[dict, float]:
    """Frames of the sorted image indices ``wanted`` as uint8 and the value mapped to 255."""
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))  # stored position -> sorted index
    wanted_set = set(int(i) for i in wanted)
    keys, frames, sixteen = [], [], set()
    for stored, (_, msg) in enumerate(bag.messages(settings.image_topic)):
        index = int(rank[stored])
        if index in wanted_set:
            image, is16 = M.frame(msg, msgtype, settings.image_size, settings.crop)
            keys.append(index)
            frames.append(image)
            sixteen.add(is16)
    if len(sixteen) > 1:
        raise ValueError(f"--image-topic {settings.image_topic} mixes 8-bit and 16-bit images")
    images, top = M.to_uint8(np.stack(frames), sixteen.pop(), settings.depth_max)
    return dict(zip(keys, images)), top


def _source(bag_path: Path, settings: ImportSettings, types: dict, stats: dict, top: float) -> dict:
    return {"kind": "ros2", "bag": str(bag_path.resolve()),
            "image_topic": settings.image_topic, "image_type": types["image"],
            "action_topic": settings.action_topic, "action_type": types["action"],
            "action_field": settings.action_field, "action_joints": list(settings.action_joints),
            "state_topic": settings.state_topic, "state_type": types.get("state"),
            "state_joints": list(settings.state_joints), "period": settings.period,
            "max_gap": settings.gap_limit, "crop": list(settings.crop) if settings.crop else None,
            "image_scale_max": top, "clock": "log time", "resampling": stats}


def _check_out(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file; name a folder for the episodes")
    if out.is_dir() and (any(out.glob("*.mcap")) or any(out.glob("*.mcap.part"))):
        raise ValueError(f"--out {out} already holds episode logs; import into an empty folder "
                         "(a folder holds one collection)")


def import_bag(bag_path: str | os.PathLike, out: str | os.PathLike,
               settings: ImportSettings) -> dict:
    """Import a bag into ``out`` (see the module docstring); returns a summary: the episode
    paths, the resampling statistics, the action and state names."""
    bag_path, out = Path(bag_path), Path(out)
    _check_out(out)
    with Bag(bag_path) as bag:
        types = {"image": bag.topic(settings.image_topic, "--image-topic", M.IMAGE_TYPES).msgtype,
                 "action": bag.topic(settings.action_topic, "--action-topic", M.ACTION_TYPES).msgtype}
        if settings.state_topic is not None:
            types["state"] = bag.topic(settings.state_topic, "--state-topic", M.STATE_TYPES).msgtype
        stored_t = np.array([t for t, _ in bag.messages(settings.image_topic, decode=False)], np.int64)
        if stored_t.size < 2:
            raise ValueError(f"--image-topic {settings.image_topic}: the bag holds "
                             f"{stored_t.size} frames there, fewer than the 2 an episode needs")
        order = np.argsort(stored_t, kind="stable")
        action_t, actions, action_names = _read_commands(bag, settings, types["action"])
        state_t, states, coordinates = _read_states(bag, settings)
        state_names = [c["name"] for c in coordinates]
        plan = resample(stored_t[order], action_t, state_t, settings)
        if not plan.episodes:
            raise ValueError(_no_episode_reason(plan.stats, settings))
        wanted = np.unique(np.concatenate([ep["image"] for ep in plan.episodes]))
        frames, top = _read_frames(bag, settings, types["image"], order, wanted)
    record = {
        "policy": "recorded", "task": settings.task, "corruption": None,
        "image_shape": [1, settings.image_size, settings.image_size],
        "action_dim": int(actions.shape[1]), "action_low": actions.min(0).tolist(),
        "action_high": actions.max(0).tolist(), "action_names": action_names,
        "state_names": state_names, "state_coordinates": coordinates,
        "control_period": float(settings.period),
        "start_state": None, "task_options": {},
    }
    paths = _write(out, plan, frames, actions, states, record,
                   _source(bag_path, settings, types, plan.stats, top), settings.period)
    return {"paths": paths, "stats": plan.stats, "action_names": action_names,
            "state_names": state_names, "types": types, "image_scale_max": top}


def _no_episode_reason(stats: dict, settings: ImportSettings) -> str:
    return (f"no episode of {settings.frames} frames at {settings.period} s: the recording's "
            f"{stats['segments']} segment(s) (split at frame gaps over {settings.gap_limit} s) give "
            f"{stats['grid_points']} grid frames after the first command "
            f"({stats['dropped_before_first_action']} before it); lower --frames, raise --max-gap, "
            "or check that the commands overlap the frames")


def _write(out: Path, plan: Resampled, frames: dict, actions: np.ndarray, states: np.ndarray,
           record: dict, source: dict, period: float) -> list[str]:
    paths = []
    with folder_lock(out):
        _check_out(out)
        for i, ep in enumerate(plan.episodes):
            T = len(ep["times"])
            meta = {**record, "seed": i, "n_frames": T,
                    "source": {**source, "segment": int(ep["segment"]),
                               "start_ns": int(ep["times"][0])}}
            path = out / f"episode_{i:05d}.mcap"
            with EpisodeWriter(path, meta) as writer:
                for k in range(T):
                    t = k * period
                    writer.log_image(IMAGE_TOPIC, frames[int(ep["image"][k])], t)
                    state = states[ep["state"][k]] if ep["state"][k] >= 0 else np.zeros(0)
                    writer.log_vector(STATE_TOPIC, k, state, t)
                    if k < T - 1:
                        writer.log_vector(ACTION_TOPIC, k, actions[ep["action"][k]], t + 0.5 * period)
                    writer.flush()
            paths.append(str(path))
    return paths


def parse_crop(text: str | None) -> tuple[int, int, int, int] | None:
    """``--crop X,Y,W,H`` as four integers."""
    if text is None:
        return None
    try:
        values = tuple(int(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 4:
        raise ValueError(f"--crop expects X,Y,W,H (four integers, in pixels), got {text!r}")
    return values


def parse_names(text: str | None) -> tuple[str, ...]:
    """``--action-joints a,b`` as a tuple of names."""
    return tuple(n.strip() for n in text.split(",") if n.strip()) if text else ()


def summary_lines(result: dict, out: Path, settings: ImportSettings,
                  train_hint: Sequence[str] = ()) -> list[str]:
    """What ``lgssm import`` prints: episodes, the spread of frame gaps, what was dropped."""
    s = result["stats"]
    g = s["frame_gaps_s"]
    lines = [
        f"wrote {len(result['paths'])} episodes of {settings.frames} frames "
        f"({settings.period} s period, {settings.image_size}x{settings.image_size} gray) to {out}",
        f"frame gaps: median {g.get('median', 0):.4f} s, 5-95% {g.get('p05', 0):.4f}-"
        f"{g.get('p95', 0):.4f} s, max {g.get('max', 0):.4f} s over {s['frames_in_bag']} frames; "
        f"{s['segments']} segment(s) split at gaps over {settings.gap_limit:g} s",
        f"resampling: {s['grid_points']} grid frames, {s['frames_used']} distinct frames used, "
        f"nearest frame within {s['frame_offset_max_s']:.4f} s (mean {s['frame_offset_mean_s']:.4f}); "
        f"dropped {s['dropped_before_first_action']} before the first command and "
        f"{s['dropped_remainder']} at segment ends; a command held up to {s['action_held_max_s']:.3f} s",
        f"actions ({len(result['action_names'])}): {', '.join(result['action_names'])}; "
        f"state ({len(result['state_names'])}): {', '.join(result['state_names']) or 'none'}"
        + ("" if s["state_offset_max_s"] is None
           else f", nearest message within {s['state_offset_max_s']:.4f} s"),
    ]
    return lines + list(train_hint)
