"""Fused CPU kernels (plain C, ``kernels.c``), compiled on first use and called through ctypes.

Eager PyTorch spends about 3 µs dispatching each small operation, and a Kalman step is some
16 of them, so a filter over small states is bound by dispatch, not arithmetic. The kernels
run a whole loop in one call: a forward pass of :func:`lgssm_ppl.kalman.filter`
(``kf_body.h``), the mean-only rollout of the GRU dynamics that the MPC re-linearises
around (``rollout_body.h``, :func:`lgssm_ppl.dynamics.rollout`), both without a backward, and
the training step's log-marginal of the ``gru_filtered`` filter with its analytic adjoint
(``gru_filter_body.h``, :mod:`lgssm_ppl.native.gru_filter`).

The library is built with the system C compiler (``$CC``, else ``cc``) into
``$LGSSM_CACHE_DIR`` (default ``$XDG_CACHE_HOME/lgssm-ppl`` or ``~/.cache/lgssm-ppl``; where
that is not writable, a folder of the user's in the temp directory), under a file name that
hashes the sources and flags, so an edited kernel is rebuilt. It needs no Python or torch
headers. Where no compiler works, :func:`library` returns None,
:func:`unavailable_reason` says why, and ``filter`` uses its torch paths.
``LGSSM_NATIVE=0`` turns the kernel off.
"""
from __future__ import annotations

import contextlib
import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path
from typing import Iterator, Optional

from lgssm_ppl._atomic import file_lock

__all__ = ["library", "unavailable_reason", "cache_dir", "check_private", "disabled"]

_HERE = Path(__file__).resolve().parent
_SOURCES = ("kernels.c", "kf_body.h", "rollout_body.h", "gru_filter_body.h")
_FLAGS = ("-O3", "-std=c99", "-shared", "-fPIC")
# tuned for the CPU that builds it (the GRU rollout's mat-vecs run ~25% faster with AVX);
# the cache name hashes the CPU's model and flags, so a home folder shared by different
# machines keeps one build per CPU, and a compiler that refuses the flag builds without it
_NATIVE = "-march=native"

_lib: Optional[ctypes.CDLL] = None
_reason: Optional[str] = None
_tried = False
_disabled = 0


def cache_dir() -> Path:
    """Where compiled kernels are kept: ``$LGSSM_CACHE_DIR``, else the user cache folder."""
    if os.environ.get("LGSSM_CACHE_DIR"):
        return Path(os.environ["LGSSM_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "lgssm-ppl"


def _compiler() -> Optional[str]:
    cc = os.environ.get("CC") or "cc"
    return shutil.which(cc) or shutil.which("gcc") or shutil.which("clang")


def _cpu_signature() -> str:
    """The CPU's model name and feature flags (Linux), else the platform's processor."""
    try:
        with open("/proc/cpuinfo") as f:
            lines = [ln for ln in f.read().splitlines()
                     if ln.startswith(("model name", "flags", "Features", "CPU part"))]
        return "\n".join(sorted(set(lines)))
    except OSError:
        return platform.processor()


def _build(cc: str, target: Path) -> None:
    """Compile the sources into ``target`` atomically (a temp file, then a rename)."""
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
    os.close(fd)
    try:
        for flags in ((*_FLAGS, _NATIVE), _FLAGS):
            cmd = [cc, *flags, "-o", tmp, str(_HERE / "kernels.c"), "-lm"]
            done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
            if done.returncode == 0:
                break
        if done.returncode != 0:
            detail = done.stderr.strip() or done.stdout.strip()
            raise RuntimeError(f"`{' '.join(cmd)}` failed with exit code {done.returncode}"
                               + (f": {detail}" if detail else ""))
        os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def _bind(lib: ctypes.CDLL) -> ctypes.CDLL:
    long, ptr = ctypes.c_long, ctypes.c_void_p
    for name in ("kf_forward_f32", "kf_forward_f64"):
        fn = getattr(lib, name)
        # N, T, Dz, Da, Du; A, B, u, C, R with (ptr, sn, sk); Q, m0, P0 with (ptr, sn);
        # a, alpha with (ptr, sn, sk); five output pointers
        fn.argtypes = [long] * 5 + [ptr, long, long] * 5 + [ptr, long] * 3 + [ptr, long, long] * 2 \
            + [ptr] * 5
        fn.restype = long
    for name in ("gru_rollout_f32", "gru_rollout_f64"):
        fn = getattr(lib, name)
        # N, T, Dz, Da, Du, H, K, reads_a; z0, a0, h0, u; WihT, bih, WhhT, bhh, WlT, bl;
        # Ab, Bb, Cb; seven output pointers; work
        fn.argtypes = [long] * 8 + [ptr] * 4 + [ptr] * 6 + [ptr] * 3 + [ptr] * 7 + [ptr]
        fn.restype = None
    # N, T, Dz, Da, Du, H, K; a, u, alpha; 17 weights; ll and the tape (ms, Ps, hs, gates)
    lib.gru_filter_fwd.argtypes = [long] * 7 + [ptr] * 3 + [ptr] * 17 + [ptr] * 5
    lib.gru_filter_fwd.restype = long
    # the same inputs, the tape and g; da, du, dgi, dgh, dl and 8 gradients
    lib.gru_filter_bwd.argtypes = [long] * 7 + [ptr] * 3 + [ptr] * 17 + [ptr] * 5 + [ptr] * 13
    lib.gru_filter_bwd.restype = long
    lib.kf_max_dim.restype = long
    return lib


def check_private(folder: Path) -> None:
    """Create ``folder`` for this user only, and refuse one that another user could write:
    a library loaded from a shared temp directory must not be someone else's."""
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    st = folder.stat()
    if hasattr(os, "getuid") and (st.st_uid != os.getuid() or st.st_mode & 0o022):
        raise OSError(f"{folder} is not private to this user (owner {st.st_uid}, mode "
                      f"{oct(st.st_mode & 0o777)}); remove it or set LGSSM_CACHE_DIR")


def _load() -> ctypes.CDLL:
    """Build the library where its cached copy is missing, then load it; raises why not."""
    cc = _compiler()
    if cc is None:
        raise RuntimeError("no C compiler found (set $CC, or install gcc or clang)")
    digest = hashlib.sha256()
    for name in _SOURCES:
        digest.update((_HERE / name).read_bytes())
    digest.update(" ".join((*_FLAGS, _NATIVE, platform.machine(), platform.system(),
                            _cpu_signature())).encode())
    name = f"kf-{digest.hexdigest()[:16]}.so"
    errors = []
    # the user cache, else (a read-only home) a folder of this user's in the temp directory
    user = getattr(os, "getuid", lambda: 0)()  # no getuid on Windows
    shared = Path(tempfile.gettempdir()) / f"lgssm-ppl-{user}"
    for folder in (cache_dir(), shared):
        target = folder / name
        try:
            if folder == shared:
                check_private(folder)
            if not target.exists():
                # concurrent first uses (DataLoader workers, torchrun ranks) build it once
                with file_lock(target.with_suffix(".lock")):
                    if not target.exists():
                        _build(cc, target)
            return _bind(ctypes.CDLL(str(target)))
        except (OSError, RuntimeError, subprocess.SubprocessError) as exc:
            errors.append(f"could not build or load {target}: {exc}")
            if isinstance(exc, RuntimeError):
                break  # the compiler failed: another folder will not help
    raise RuntimeError("; ".join(errors))


def library() -> Optional[ctypes.CDLL]:
    """The loaded kernel library, building it on first use; None where it cannot be built
    (with one ``RuntimeWarning`` that says why, unless ``LGSSM_NATIVE=0``)."""
    global _lib, _reason, _tried
    if _disabled:
        return None
    if _tried:
        return _lib
    _tried = True
    if os.environ.get("LGSSM_NATIVE", "1").strip().lower() in ("0", "false", "no", "off"):
        _reason = "turned off by LGSSM_NATIVE=0"
        return None
    try:
        _lib = _load()
    except RuntimeError as exc:
        _reason = str(exc)
        warnings.warn(f"lgssm_ppl: the fused C kernels are unavailable ({_reason}); the Kalman "
                      "filter and the MPC's rollout use the slower torch paths where no "
                      "gradient is recorded. Set LGSSM_NATIVE=0 to go without them quietly.",
                      RuntimeWarning, stacklevel=2)
    return _lib


@contextlib.contextmanager
def disabled() -> Iterator[None]:
    """Run the ``with`` block on the torch paths, as if the kernels were missing (no warning):
    for benchmarks that time both side by side, and for checking a result against the loop."""
    global _disabled
    _disabled += 1
    try:
        yield
    finally:
        _disabled -= 1


def unavailable_reason() -> Optional[str]:
    """Why :func:`library` returned None (None while it is available or not yet tried)."""
    if _disabled:
        return "turned off by lgssm_ppl.native.disabled()"
    library()
    return _reason
