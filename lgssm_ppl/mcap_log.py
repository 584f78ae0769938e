"""MCAP episode logs: schemas, a recoverable writer and a validating reader.

One file per episode. Every message is JSON (``message_encoding="json"``) with a ``jsonschema``
schema, which Foxglove and any MCAP reader open without generated code:

- ``/camera/image``: ``foxglove.RawImage``, ``mono8``, ``data`` base64 — what the model saw.
- ``/camera/image_clean``: the same frame before corruption (only when a corruption was applied).
- ``/camera/corruption``: per-frame corruption label (kind, occurrence, rectangle); for a
  scene perturbation also what was perturbed (``scene``: the frame's settings) and the
  system's pixels (``system_pixels``) and the shares of them it changed
  (``system_changed_fraction``, ``system_visible_fraction``; :mod:`lgssm_ppl.tasks.scene.plan`).
- ``/state``: ground truth ``{"step", "value": [...]}`` (names in the metadata), evaluation only.
- ``/action``: ``{"step", "value": [...]}``, ``u_k`` logged halfway between ``x_k`` and ``x_{k+1}``.
- any other topic (``/latent``, ``/alpha``, ``/mpc/plan``) through :meth:`EpisodeWriter.log`,
  its schema inferred from the first payload.

The episode's metadata record (name ``"episode"``) holds the task, seed, policy, corruption and
any extra keys, each value JSON-encoded (MCAP metadata values are strings).

Recovery: the writer writes ``NAME.<pid>-<token>.mcap.part`` (created exclusively, a name no
other writer shares, see :func:`lgssm_ppl._atomic.open_part`) and closes each control step as
its own CRC'd chunk, so a killed process leaves every finished step on disk;
:meth:`EpisodeWriter.close` finishes the summary and renames the file to ``NAME.mcap``
(atomic, never through a symlink). The reader streams records without seeking
(:mod:`lgssm_ppl.mcap_records`: regular files only, bounded decompression), so it reads such a
``.part`` file, keeps every complete frame and reports how many were lost. It checks the
metadata's types, each frame's size against ``image_shape`` and that actions are finite,
naming the file and the key or step. A CRC mismatch inside the file is corruption, not truncation,
and is an error naming the file and byte offset: skipping the chunk would silently splice two
pieces of a trajectory together.
"""
from __future__ import annotations

import base64
import dataclasses
import json
import math
import os
import warnings
import zlib
from pathlib import Path
from typing import Any

import numpy as np
from mcap.records import Channel, Chunk, Message, Metadata, Schema
from mcap.writer import Writer

from lgssm_ppl._atomic import open_part, publish_part
from lgssm_ppl.mcap_records import CorruptLogError, iter_records

__all__ = [
    "episode_logs",
    "EpisodeWriter",
    "Episode",
    "read_episode",
    "read_metadata",
    "CorruptLogError",
    "TruncatedLogWarning",
    "IMAGE_TOPIC",
    "CLEAN_IMAGE_TOPIC",
    "CORRUPTION_TOPIC",
    "STATE_TOPIC",
    "ACTION_TOPIC",
    "REWARD_TOPIC",
    "LATENT_TOPIC",
    "ALPHA_TOPIC",
    "PLAN_TOPIC",
    "jsonable",
]

IMAGE_TOPIC = "/camera/image"
CLEAN_IMAGE_TOPIC = "/camera/image_clean"
CORRUPTION_TOPIC = "/camera/corruption"
STATE_TOPIC = "/state"
ACTION_TOPIC = "/action"
# the task's own reward of each step, where it has one (dm-control's for the pendulum)
REWARD_TOPIC = "/reward"
# written by the controller (lgssm_ppl.control.policy.MPCPolicy), read back by lgssm replay
LATENT_TOPIC = "/latent"
ALPHA_TOPIC = "/alpha"
PLAN_TOPIC = "/mpc/plan"
_PART = ".part"

# foxglove.RawImage as Foxglove's JSON-schema definitions give it (bytes as base64 strings).
_RAW_IMAGE_SCHEMA = {
    "title": "foxglove.RawImage",
    "description": "A raw image",
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "title": "time",
            "properties": {"sec": {"type": "integer", "minimum": 0},
                           "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}},
        },
        "frame_id": {"type": "string"},
        "width": {"type": "integer", "minimum": 0},
        "height": {"type": "integer", "minimum": 0},
        "encoding": {"type": "string"},
        "step": {"type": "integer", "minimum": 0},
        "data": {"type": "string", "contentEncoding": "base64"},
    },
}
_VECTOR_SCHEMA = {
    "type": "object",
    "properties": {"step": {"type": "integer"},
                   "value": {"type": "array", "items": {"type": "number"}}},
}


class TruncatedLogWarning(UserWarning):
    """An episode log ended early (the writer was killed); complete frames were recovered."""


def _ns(t: float) -> int:
    return int(round(t * 1e9))


def _infer_schema(value: Any) -> dict:
    """A JSON schema describing ``value``'s structure (for a topic's first payload)."""
    if isinstance(value, bool):
        return {"type": "boolean"}
    if isinstance(value, (int, np.integer)):
        return {"type": "integer"}
    if isinstance(value, (float, np.floating)):
        return {"type": "number"}
    if isinstance(value, str):
        return {"type": "string"}
    if isinstance(value, (list, tuple, np.ndarray)):
        items = [_infer_schema(v) for v in value]
        return {"type": "array", "items": items[0] if items else {}}
    if isinstance(value, dict):
        return {"type": "object", "properties": {str(k): _infer_schema(v) for k, v in value.items()}}
    if value is None:
        return {"type": "null"}
    raise ValueError(f"cannot log a {type(value).__name__} as JSON: {value!r}")


def jsonable(value: Any, nonfinite_as_str: bool = False) -> Any:
    """Numpy (or torch) arrays and scalars, tuples and dicts with any keys as plain JSON values;
    with ``nonfinite_as_str`` NaN and infinities become strings (strict JSON has none)."""
    if hasattr(value, "tolist"):
        value = value.tolist()
    if isinstance(value, dict):
        return {str(k): jsonable(v, nonfinite_as_str) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v, nonfinite_as_str) for v in value]
    if nonfinite_as_str and isinstance(value, float) and not math.isfinite(value):
        return str(value)
    return value


# The metadata record sits outside any chunk, so no MCAP CRC covers it in an unfinished
# ``.part`` file; this entry holds a CRC-32 of the others.
_META_CRC = "_crc32"


def _meta_crc(entries: dict) -> str:
    text = json.dumps(sorted(entries.items()), separators=(",", ":"))
    return f"{zlib.crc32(text.encode()):08x}"


def _with_crc(entries: dict) -> dict:
    return {**entries, _META_CRC: _meta_crc(entries)}


def _decode_metadata(entries: dict, path: str, offset: int) -> dict:
    """The episode record's values decoded, its CRC checked (files older than the CRC have
    none and are taken as they are)."""
    entries = dict(entries)
    crc = entries.pop(_META_CRC, None)
    if crc is not None and crc != _meta_crc(entries):
        raise CorruptLogError(f"{path}: the episode metadata at byte offset {offset} fails its "
                              "CRC; the file is damaged, so it is not read")
    try:
        metadata = {k: json.loads(v) for k, v in entries.items()}
    except ValueError as err:
        raise CorruptLogError(f"{path}: the episode metadata at byte offset {offset} is not "
                              f"JSON ({err})") from None
    _check_metadata(metadata, path)
    return metadata


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


# the episode record's keys the reader relies on: (test, what is expected)
_META_TYPES = {
    "task": (lambda v: isinstance(v, str), "a string"),
    "policy": (lambda v: isinstance(v, str), "a string"),
    "seed": (_is_int, "an integer"),
    "n_frames": (lambda v: _is_int(v) and v >= 0, "an integer >= 0"),
    "image_shape": (lambda v: isinstance(v, list) and len(v) == 3
                    and all(_is_int(d) and d > 0 for d in v), "[C, H, W], positive integers"),
    "action_dim": (lambda v: _is_int(v) and v >= 0, "an integer >= 0"),
    "action_low": (lambda v: isinstance(v, list) and all(map(_is_number, v)), "a list of numbers"),
    "action_high": (lambda v: isinstance(v, list) and all(map(_is_number, v)), "a list of numbers"),
    "state_names": (lambda v: isinstance(v, list) and all(isinstance(n, str) for n in v),
                    "a list of strings"),
    "control_period": (lambda v: _is_number(v) and v > 0, "a number > 0"),
    "task_options": (lambda v: isinstance(v, dict), "a JSON object"),
    "corruption": (lambda v: v is None or isinstance(v, dict), "null or a JSON object"),
}


def _check_metadata(metadata: dict, path: str) -> None:
    """Each key the reader relies on, where present, of its type (a ``CorruptLogError``
    naming the file and the key otherwise)."""
    for key, (ok, expected) in _META_TYPES.items():
        if key in metadata and not ok(metadata[key]):
            value = metadata[key]
            raise CorruptLogError(f"{path}: episode metadata {key!r} is {value!r} (a "
                                  f"{type(value).__name__}), expected {expected}; the file was "
                                  "edited or written by another tool")


class EpisodeWriter:
    """Writes one episode to ``path`` (``NAME.mcap``) through an exclusive ``.mcap.part`` file.

    Args:
        path: final file name, ending in ``.mcap``.
        metadata: the episode record (task, seed, policy, corruption, n_frames, ...); values are
            any JSON-serialisable objects.

    Use as a context manager; leaving the block with an exception keeps the ``.part`` file
    (recoverable) instead of publishing it.
    """

    def __init__(self, path: str | os.PathLike, metadata: dict):
        self.path = os.fspath(path)
        if not self.path.endswith(".mcap"):
            raise ValueError(f"episode logs end in .mcap, got {self.path!r}")
        self._file, part = open_part(self.path)
        self.part_path = os.fspath(part)
        # Chunks are closed by flush() once per control step (recoverable granularity), so the
        # size threshold only matters for unusually large steps.
        self._writer = Writer(self._file, chunk_size=4 << 20, enable_data_crcs=True)
        self._writer.start(profile="", library="lgssm-ppl")
        self._channels: dict[str, int] = {}
        self._writer.add_metadata("episode", _with_crc({str(k): json.dumps(jsonable(v))
                                                        for k, v in metadata.items()}))
        self._writer.flush()
        self._closed = False

    def _channel(self, topic: str, schema_name: str, schema: dict) -> int:
        channel = self._channels.get(topic)
        if channel is None:
            schema_id = self._writer.register_schema(
                name=schema_name, encoding="jsonschema", data=json.dumps(schema).encode()
            )
            channel = self._writer.register_channel(topic=topic, message_encoding="json", schema_id=schema_id)
            self._channels[topic] = channel
        return channel

    def _write(self, channel: int, payload: dict, t: float) -> None:
        if self._closed:
            raise ValueError(f"episode log {self.path!r} is already closed")
        ns = _ns(t)
        self._writer.add_message(channel, log_time=ns, publish_time=ns,
                                 data=json.dumps(payload, separators=(",", ":")).encode())

    def log(self, topic: str, payload: dict, t: float, schema: dict | None = None) -> None:
        """Log a JSON ``payload`` on ``topic`` at time ``t`` (seconds); schema from first use.

        Args:
            topic: e.g. ``"/latent"``.
            payload: dict of JSON values or numpy arrays (converted to lists).
            t: log time in seconds of simulated time.
            schema: JSON schema for the topic; inferred from this payload when ``None``.
        """
        if not isinstance(payload, dict):
            raise ValueError(f"payload for {topic!r} must be a dict, got {type(payload).__name__}")
        payload = jsonable(payload)
        if topic not in self._channels:
            schema = schema or _infer_schema(payload)
            self._channel(topic, "lgssm_ppl" + topic.replace("/", "."), schema)
        self._write(self._channels[topic], payload, t)

    def log_vector(self, topic: str, step: int, value: np.ndarray, t: float) -> None:
        """Log ``{"step": step, "value": value}`` (``/action``, ``/state``)."""
        value = np.asarray(value, dtype=np.float64)
        if value.ndim != 1:
            raise ValueError(f"{topic} values are vectors (D,), got shape {value.shape}")
        self.log(topic, {"step": int(step), "value": value.tolist()}, t, schema=_VECTOR_SCHEMA)

    def log_image(self, topic: str, image: np.ndarray, t: float, frame_id: str = "camera") -> None:
        """Log a uint8 ``(H, W)`` grayscale image as ``foxglove.RawImage`` (``mono8``)."""
        image = np.asarray(image)
        if image.dtype != np.uint8 or image.ndim != 2:
            raise ValueError(f"images are logged as mono8: uint8 (H, W), got {image.dtype} {image.shape}")
        H, W = image.shape
        ns = _ns(t)
        payload = {
            "timestamp": {"sec": ns // 10**9, "nsec": ns % 10**9},
            "frame_id": frame_id,
            "width": W,
            "height": H,
            "encoding": "mono8",
            "step": W,
            "data": base64.b64encode(np.ascontiguousarray(image).tobytes()).decode("ascii"),
        }
        channel = self._channel(topic, "foxglove.RawImage", _RAW_IMAGE_SCHEMA)
        self._write(channel, payload, t)

    def flush(self) -> None:
        """Close the current chunk and hand it to the OS: everything so far survives a kill."""
        self._writer.flush()

    def close(self) -> str:
        """Write the summary and publish the file as ``path``; returns ``path``."""
        if not self._closed:
            self._writer.finish()
            self._closed = True
            publish_part(self._file, self.part_path, self.path)
        return self.path

    def abort(self) -> None:
        """Stop writing, keeping the ``.part`` file with every flushed step."""
        if not self._closed:
            self._file.close()
            self._closed = True

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


@dataclasses.dataclass
class Episode:
    """One episode read back from its log.

    Attributes:
        path: the file read.
        metadata: the ``"episode"`` metadata record, values decoded from JSON.
        images: uint8 ``(T, H, W)``, what the policy saw (``/camera/image``).
        clean_images: uint8 ``(T, H, W)`` before corruption, or ``None`` when none was applied.
        actions: float64 ``(T-1, Du)``; ``actions[k]`` moved ``x_k`` to ``x_{k+1}``.
        states: float64 ``(T, Ds)`` ground truth.
        times: float64 ``(T,)`` frame times in seconds.
        topics: every other topic: ``topic -> [(t, payload), ...]`` in log order.
        complete: the file was closed properly (footer and CRCs checked).
        lost_frames: frames the metadata announced but the file did not hold (0 when complete).
    """

    path: str
    metadata: dict
    images: np.ndarray
    clean_images: np.ndarray | None
    actions: np.ndarray
    states: np.ndarray
    times: np.ndarray
    topics: dict
    complete: bool
    lost_frames: int

    @property
    def n_frames(self) -> int:
        return int(self.images.shape[0])


def _decode_image(payload: dict, path: str, topic: str, k: int,
                  shape: tuple[int, int] | None) -> np.ndarray:
    """Frame ``k`` of ``topic``, checked against the metadata's ``(H, W)`` (``shape``)."""
    if not isinstance(payload, dict) or payload.get("encoding") != "mono8":
        got = payload.get("encoding") if isinstance(payload, dict) else type(payload).__name__
        raise CorruptLogError(f"{path}: expected mono8 images on {topic}, found {got!r}")
    H, W, step = (payload.get(key) for key in ("height", "width", "step"))
    if not all(_is_int(v) and v >= 0 for v in (H, W, step)) or step < W:
        raise CorruptLogError(f"{path}: frame {k} on {topic} declares height {H!r}, width {W!r}, "
                              f"step {step!r}, expected integers with step >= width")
    if shape is not None and (H, W) != shape:
        raise CorruptLogError(f"{path}: frame {k} on {topic} is {H}x{W}, but the metadata's "
                              f"image_shape says {shape[0]}x{shape[1]}; the file is damaged or "
                              "was written by another tool")
    try:
        raw = np.frombuffer(base64.b64decode(payload.get("data", ""), validate=True), np.uint8)
    except (ValueError, TypeError):
        raise CorruptLogError(f"{path}: frame {k} on {topic} is not base64 data") from None
    if raw.size != H * step:
        raise CorruptLogError(f"{path}: frame {k} on {topic} holds {raw.size} bytes, expected "
                              f"{H}x{step}")
    return raw.reshape(H, step)[:, :W]


def _vectors(messages: list, n: int, dim: int, topic: str, path: str,
             finite: bool = True) -> np.ndarray:
    """The first ``n`` ``value`` vectors of ``topic`` as float64 ``(n, dim)``: each a list of
    ``dim`` numbers, finite where ``finite`` (a ``CorruptLogError`` naming the file and step
    otherwise)."""
    out = np.zeros((n, dim), np.float64)
    for k, (_, payload) in enumerate(messages[:n]):
        value = payload.get("value") if isinstance(payload, dict) else None
        if not (isinstance(value, list) and len(value) == dim and all(map(_is_number, value))):
            raise CorruptLogError(f"{path}: {topic} at step {k} is {value!r}, expected a list of "
                                  f"{dim} numbers")
        out[k] = value
    bad = ~np.isfinite(out).all(1)
    if finite and bad.any():
        steps = np.flatnonzero(bad)
        raise CorruptLogError(f"{path}: {topic} holds non-finite values (NaN or inf) at step(s) "
                              f"{', '.join(map(str, steps[:5]))}{', ...' if len(steps) > 5 else ''}; "
                              "an episode log's values must be finite")
    return out


def _part_hint(path: str) -> str:
    """`` (unfinished: NAME.part)`` when a writer left (or is writing) a ``.part`` of ``path``."""
    stem, dot, ext = os.path.basename(path).partition(".")
    folder = os.path.dirname(path) or "."
    try:
        parts = sorted(n for n in os.listdir(folder) if n.endswith(_PART) and n.startswith(stem + ".")
                       and n[:-len(_PART)].endswith(dot + ext))
    except OSError:
        return ""
    return f" (an unfinished {os.path.join(folder, parts[0])} exists)" if parts else ""


def read_metadata(path: str | os.PathLike) -> dict:
    """The episode metadata record of a log (CRC checked), reading only the start of the file.

    Raises:
        ValueError: not an MCAP file, or no episode metadata before the first message.
    """
    path = os.fspath(path)
    records = iter_records(path)
    for record, offset in records:
        if isinstance(record, Metadata) and record.name == "episode":
            records.close()
            return _decode_metadata(record.metadata, path, offset)
        if isinstance(record, (Message, Chunk)):
            break
    records.close()
    raise ValueError(f"{path} is not an episode log: it has no 'episode' metadata")


def read_episode(path: str | os.PathLike) -> Episode:
    """Read an episode log, validating CRCs; recovers the complete frames of a truncated file.

    Args:
        path: ``NAME.mcap`` or an unfinished ``NAME.mcap.part``.

    Returns:
        an :class:`Episode`; when the file is truncated, ``complete`` is ``False``,
        ``lost_frames`` counts the missing frames and a :class:`TruncatedLogWarning` is issued.

    Raises:
        FileNotFoundError: no such file.
        ValueError: not an MCAP file, or not an episode log (no ``"episode"`` metadata).
        CorruptLogError: a CRC mismatch or unparsable record inside the file.
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        if os.path.islink(path):
            raise FileNotFoundError(f"{path} is a symlink to {os.readlink(path)!r}, which does "
                                    "not exist; remove the link or restore its target")
        raise FileNotFoundError(f"episode log {path} does not exist{_part_hint(path)}")
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    messages: dict[str, list[tuple[int, dict]]] = {}
    metadata = None
    records = iter_records(path)
    while True:
        try:
            record, offset = next(records)
        except StopIteration as stop:
            complete, truncated_at = stop.value
            break
        if isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            channels[record.id] = record
        elif isinstance(record, Metadata) and record.name == "episode" and metadata is None:
            metadata = _decode_metadata(record.metadata, path, offset)
        elif isinstance(record, Message):
            channel = channels.get(record.channel_id)
            if channel is None:
                raise CorruptLogError(f"{path}: message at offset {offset} on unknown channel {record.channel_id}")
            try:
                payload = json.loads(record.data)
            except ValueError as err:
                raise CorruptLogError(f"{path}: message at offset {offset} on {channel.topic} is not JSON") from err
            messages.setdefault(channel.topic, []).append((record.log_time, payload))
    if metadata is None and not complete:
        raise ValueError(f"{path} is truncated at byte {truncated_at}, before its episode metadata: "
                         f"nothing to recover")
    if metadata is None:
        raise ValueError(f"{path} is an MCAP file but not an episode log: it has no 'episode' metadata")

    shape = tuple(metadata["image_shape"][-2:]) if "image_shape" in metadata else None

    def decoded(topic):
        return [_decode_image(p, path, topic, k, shape)
                for k, (_, p) in enumerate(messages.pop(topic, []))]

    images = decoded(IMAGE_TOPIC)
    clean = decoded(CLEAN_IMAGE_TOPIC) if CLEAN_IMAGE_TOPIC in messages else None
    states = messages.pop(STATE_TOPIC, [])
    actions = messages.pop(ACTION_TOPIC, [])
    # A frame is complete once its image (and clean image) and state are on disk.
    T = min(len(images), len(states), len(clean) if clean is not None else len(images))
    announced = int(metadata.get("n_frames", T))
    lost = max(0, announced - T) if not complete else 0
    if complete and (T != announced or len(actions) != max(T - 1, 0)):
        raise CorruptLogError(
            f"{path}: closed log holds {T} frames and {len(actions)} actions, but its metadata "
            f"announces {announced} frames"
        )
    if not complete:
        warnings.warn(
            f"{path} is truncated at byte {truncated_at} (writer stopped early): recovered "
            f"{T} complete frames of {announced}; {lost} lost",
            TruncatedLogWarning,
            stacklevel=2,
        )
    H, W = metadata.get("image_shape", [1, 0, 0])[-2:]
    Du = int(metadata.get("action_dim", len(actions[0][1]["value"]) if actions else 0))
    Ds = len(metadata.get("state_names", states[0][1]["value"] if states else []))

    def frames(imgs):
        return np.stack(imgs[:T]) if T else np.zeros((0, H, W), np.uint8)

    return Episode(
        path=path,
        metadata=metadata,
        images=frames(images),
        clean_images=frames(clean) if clean is not None else None,
        actions=_vectors(actions, max(T - 1, 0), Du, ACTION_TOPIC, path),
        # ground truth of a simulation that blew up may be NaN: read as logged
        states=_vectors(states, T, Ds, STATE_TOPIC, path, finite=False),
        times=np.array([t for t, _ in states[:T]], dtype=np.float64) * 1e-9,
        topics={topic: [(t * 1e-9, p) for t, p in msgs] for topic, msgs in messages.items()},
        complete=complete,
        lost_frames=lost,
    )


def episode_logs(sources) -> list[Path]:
    """The episode logs ``sources`` name: each file as given, and every ``*.mcap`` of each
    folder in name order.

    Raises:
        FileNotFoundError: a folder holds no ``*.mcap`` file, or a source does not exist.
    """
    files: list[Path] = []
    for source in map(Path, sources):
        if source.is_dir():
            found = sorted(source.glob("*.mcap"))
            if not found:
                raise FileNotFoundError(f"no *.mcap episode logs in {source}")
            files += found
        elif source.exists():
            files.append(source)
        else:
            raise FileNotFoundError(f"no episode log or folder at {str(source)!r}")
    return files
