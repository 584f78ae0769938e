"""A ROS 2 bag opened for reading through ``rosbags``: its topics and one topic's messages.

A bag is a directory holding ``metadata.yaml`` and its storage files (what ``ros2 bag record``
writes), or a single ``.mcap`` file (what other MCAP writers produce). Message types come from
the definitions stored in the bag; a bag without them is read with the ROS 2 Humble types.
Messages are taken in the order the bag stores them, with their receive (log) time in
nanoseconds. Every failure to read (no such path, not a bag, a truncated or damaged file) is a
``ValueError`` or ``FileNotFoundError`` of one line naming the bag.
"""
from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any, Iterator

__all__ = ["Bag", "TopicInfo", "require_ros2"]

EXTRA_HINT = "install the ros2 extra: pip install 'lgssm-ppl[ros2]'"


def require_ros2(what: str) -> None:
    """A ``ValueError`` naming the extra to install when ``rosbags`` is missing."""
    try:
        import rosbags  # noqa: F401
    except ImportError:
        raise ValueError(f"{what} reads and writes ROS 2 bags with rosbags, which is not "
                         f"installed; {EXTRA_HINT}") from None


@dataclasses.dataclass(frozen=True)
class TopicInfo:
    """One topic of a bag: its message type and how many messages it holds."""

    name: str
    msgtype: str
    count: int

    def describe(self) -> str:
        return f"{self.name} ({self.msgtype}, {self.count} messages)"


def _reader_errors() -> tuple[type[BaseException], ...]:
    """What reading a damaged file raises: rosbags' own errors, and whatever its decoders and
    decompressors raise on bytes that are not what a record header promised."""
    return (Exception,)


class Bag:
    """A bag open for reading; use as a context manager.

    Args:
        path: the bag directory or ``.mcap`` file.
    """

    def __init__(self, path: str | os.PathLike):
        require_ros2("lgssm import")
        self.path = Path(path)
        if not self.path.exists():
            raise FileNotFoundError(f"no ROS 2 bag at {str(self.path)!r}; pass a bag directory "
                                    "(with metadata.yaml) or an .mcap file")
        if self.path.is_dir() and not (self.path / "metadata.yaml").exists():
            found = sorted(p.name for p in self.path.glob("*.mcap"))
            hint = (f"; it holds {found[0]}: pass that file" if found
                    else "; pass a bag directory written by ros2 bag record, or an .mcap file")
            raise ValueError(f"{self.path} is a directory without metadata.yaml, so not a ROS 2 "
                             f"bag{hint}")
        if self.path.is_file() and self.path.suffix != ".mcap":
            raise ValueError(f"{self.path}: a ROS 2 bag here is a directory or an .mcap file, "
                             f"not a {self.path.suffix or 'suffix-less'} file")
        self._reader = None

    def __enter__(self) -> "Bag":
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        try:
            self._reader = AnyReader([self.path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
            self._reader.open()
        except _reader_errors() as err:
            self._reader = None
            raise ValueError(f"{self.path} cannot be read as a ROS 2 bag ({_what(err)}); the "
                             "file is truncated, damaged or not a bag") from None
        return self

    def __exit__(self, *exc) -> None:
        if self._reader is not None:
            self._reader.close()
            self._reader = None

    @property
    def topics(self) -> dict[str, TopicInfo]:
        """Every topic of the bag by name."""
        out: dict[str, TopicInfo] = {}
        for conn in self._reader.connections:
            seen = out.get(conn.topic)
            count = conn.msgcount + (seen.count if seen else 0)
            out[conn.topic] = TopicInfo(conn.topic, conn.msgtype, count)
        return dict(sorted(out.items()))

    def describe_topics(self) -> str:
        topics = self.topics
        return ", ".join(t.describe() for t in topics.values()) if topics else "none"

    def topic(self, name: str, option: str, accepted: tuple[str, ...]) -> TopicInfo:
        """Topic ``name`` (given as ``option``), checked to exist and to carry one of the
        ``accepted`` message types; a ``ValueError`` listing the bag's topics otherwise."""
        info = self.topics.get(name)
        if info is None:
            raise ValueError(f"{option} {name!r}: {self.path} has no such topic; its topics: "
                             f"{self.describe_topics()}")
        if info.msgtype not in accepted:
            raise ValueError(f"{option} {name!r} carries {info.msgtype}; expected "
                             f"{' or '.join(accepted)}")
        return info

    def messages(self, topic: str, decode: bool = True) -> Iterator[tuple[int, Any]]:
        """``(log time in ns, message)`` of ``topic`` in stored order; with ``decode=False``
        the message is ``None`` (for the times alone, without deserialising)."""
        reader = self._reader
        connections = [c for c in reader.connections if c.topic == topic]
        try:
            for conn, t, raw in reader.messages(connections=connections):
                yield int(t), (reader.deserialize(raw, conn.msgtype) if decode else None)
        except _reader_errors() as err:
            raise ValueError(f"{self.path}: reading {topic} failed ({_what(err)}); the bag is "
                             "truncated or damaged") from None


def _what(err: BaseException) -> str:
    text = str(err).strip().splitlines()
    return f"{type(err).__name__}: {text[0]}" if text else type(err).__name__
