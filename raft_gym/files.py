"""The one way raft-gym writes a file that must never be seen half-written: :func:`atomic_path`.

A writer writes a temporary file next to ``path`` (same directory, so the rename cannot cross file systems);
on success the file is fsynced, ``os.replace``-d onto ``path`` (atomic on POSIX) and the directory fsynced;
on any exception the temporary file is removed and ``path`` keeps its old content (or stays absent). A job
killed at any moment therefore leaves either the old file or the new one, never a partial one.

    with atomic_path("runs/x/ckpt.pt") as tmp:      # writers that want a file name (torch.save, h5py, gzip)
        torch.save(state, tmp)
    write_atomic("runs/x/metrics.json", text)       # str or bytes
"""
from __future__ import annotations

import hashlib
import json
import os
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

__all__ = ["atomic_path", "write_atomic", "write_json_atomic", "sha256_file"]


def _fsync_dir(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:  # platforms without directory fds
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` (parents created); publish it onto ``path`` when the block ends
    without an exception, else delete it (module docstring). The temporary name keeps ``path``'s suffixes,
    so writers that infer a format from the name (``.gz``, ``.png``) behave as for ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=f".tmp{''.join(path.suffixes)}")
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    _fsync_dir(path.parent)


def write_atomic(path: str | os.PathLike, data: str | bytes) -> Path:
    """Write ``data`` (str as UTF-8, or bytes) to ``path`` through :func:`atomic_path`; returns the Path."""
    if not isinstance(data, (str, bytes)):
        raise TypeError(f"write_atomic writes str or bytes, got {type(data).__name__}")
    with atomic_path(path) as tmp:
        tmp.write_bytes(data.encode("utf-8") if isinstance(data, str) else data)
    return Path(path)


def write_json_atomic(path: str | os.PathLike, data, indent: int | None = 1) -> Path:
    """``data`` as JSON (no NaN / inf: strict JSON) through :func:`write_atomic`."""
    return write_atomic(path, json.dumps(data, indent=indent, allow_nan=False) + "\n")


def sha256_file(path: str | os.PathLike) -> str:
    """SHA-256 (hex) of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()
