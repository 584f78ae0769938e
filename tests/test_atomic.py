"""Atomic writes: a failed write keeps the old file; concurrent writers never share a temp file."""
import errno
import os
import threading
import time

import pytest

from lgssm_ppl._atomic import LockedError, atomic_write, atomic_write_text, file_lock, remove_stale_temps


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


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EROFS], ids=["full disk", "read-only"])
def test_filesystem_faults_name_the_target_and_leave_no_temp(tmp_path, monkeypatch, code):
    target = tmp_path / "checkpoint.pt"
    atomic_write(target, lambda f: f.write(b"old"))

    def fail(fd):
        raise OSError(code, os.strerror(code))

    monkeypatch.setattr(os, "fsync", fail)
    with pytest.raises(OSError) as info:
        atomic_write(target, lambda f: f.write(b"new"))
    assert info.value.errno == code and info.value.filename == str(target)
    assert target.read_bytes() == b"old" and [p.name for p in tmp_path.iterdir()] == ["checkpoint.pt"]


def test_a_folder_where_a_file_is_expected(tmp_path):
    with pytest.raises(IsADirectoryError) as info:
        atomic_write(tmp_path, lambda f: f.write(b"x"))
    assert info.value.filename == str(tmp_path) and list(tmp_path.iterdir()) == []


def test_stale_temps_are_removed_and_a_held_lock_refuses(tmp_path):
    (tmp_path / ".checkpoint.pt.abc123.tmp").write_bytes(b"half")
    (tmp_path / "checkpoint.pt").write_bytes(b"whole")
    assert [p.name for p in remove_stale_temps(tmp_path, "checkpoint.pt")] == [".checkpoint.pt.abc123.tmp"]
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint.pt"]
    with file_lock(tmp_path / ".lock", blocking=False):
        with pytest.raises(LockedError):
            with file_lock(tmp_path / ".lock", blocking=False):
                pass


@pytest.mark.skipif(os.name != "posix", reason="folders are locked through their descriptor on POSIX")
def test_a_folder_lock_leaves_no_file(tmp_path):
    with file_lock(tmp_path, blocking=False):
        with pytest.raises(LockedError):
            with file_lock(tmp_path, blocking=False):
                pass
    assert list(tmp_path.iterdir()) == []


def test_an_atomic_write_gets_the_mode_an_in_place_write_would(tmp_path):
    """Not mkstemp's 0600: a new file gets 0666 less the umask (readable by the group and
    others under the usual 022), and a rewritten file keeps its own mode."""
    old = os.umask(0o022)
    try:
        new = atomic_write_text(tmp_path / "new.txt", "a")
        assert new.stat().st_mode & 0o777 == 0o644
        kept = tmp_path / "kept.txt"
        kept.write_text("old")
        os.chmod(kept, 0o640)
        atomic_write_text(kept, "new")
        assert kept.stat().st_mode & 0o777 == 0o640 and kept.read_text() == "new"
    finally:
        os.umask(old)
