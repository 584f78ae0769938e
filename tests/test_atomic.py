"""Atomic writes: a failed write keeps the old file; concurrent writers never share a temp file."""
import threading
import time

import pytest

from lgssm_ppl._atomic import atomic_write, atomic_write_text, file_lock


def test_failed_write_keeps_the_old_file_and_leaves_no_temp(tmp_path):
    target = tmp_path / "sub" / "state.bin"
    atomic_write(target, lambda f: f.write(b"old"))

    def broken(f):
        f.write(b"half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        atomic_write(target, broken)
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in target.parent.iterdir()) == ["state.bin"]


def test_concurrent_writers_of_one_target(tmp_path):
    target = tmp_path / "index.json"
    errors = []

    def writer(i):
        try:
            for _ in range(50):
                atomic_write_text(target, str(i) * 1000)
        except Exception as exc:  # pragma: no cover - the failure being tested for
            errors.append(exc)

    threads = [threading.Thread(target=writer, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    text = target.read_text()
    assert len(text) == 1000 and len(set(text)) == 1  # one writer's whole file
    assert [p.name for p in tmp_path.iterdir()] == ["index.json"]


def test_file_lock_serialises(tmp_path):
    lock, inside, overlaps = tmp_path / ".lock", [], []

    def worker():
        for _ in range(20):
            with file_lock(lock):
                inside.append(1)
                time.sleep(0.001)  # without the lock the other threads get in here
                if len(inside) > 1:
                    overlaps.append(len(inside))
                inside.pop()

    threads = [threading.Thread(target=worker) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert overlaps == []
