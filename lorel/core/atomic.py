"""Atomic file and folder writes: a reader sees the old version or the new one, never half of one.

Everything is written under a hidden temporary name beside its destination (same
file system, so the final ``os.replace`` is atomic) and removed again if the
write fails.
"""

from __future__ import annotations

import os
import shutil
import threading
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator


def temp_sibling(path: str | os.PathLike, tag: str = "tmp", unique: bool = False) -> Path:
    """A hidden name beside ``path`` that keeps its suffix (matplotlib, h5py and OpenCV pick formats by it).
    ``unique`` adds the thread, for writers of one name in several threads of a process (a server)."""
    path = Path(path)
    who = f"{os.getpid()}.{threading.get_ident()}" if unique else f"{os.getpid()}"
    return path.with_name(f".{path.stem}.{tag}-{who}{path.suffix}")


def fsync_path(path: str | os.PathLike) -> None:
    """Flush a file's (or a folder's entries') bytes to the disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_tree(folder: str | os.PathLike) -> None:
    """fsync every file below ``folder``, then the folders themselves (deepest first)."""
    folder = Path(folder)
    dirs = [folder]
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            fsync_path(p)
        elif p.is_dir():
            dirs.append(p)
    for d in reversed(dirs):
        fsync_path(d)


@contextmanager
def atomic_path(path: str | os.PathLike, *, durable: bool = False, unique: bool = False) -> Iterator[Path]:
    """Yields a temporary file path; on a clean exit it replaces ``path``, on an error it is deleted.

    ``durable``: the bytes and the new name are on the disk before this returns (fsync of the file and its
    folder), so a power cut never leaves the final name over data the disk does not have.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_sibling(path, unique=unique)
    try:
        yield tmp
        if durable:
            fsync_path(tmp)
        os.replace(tmp, path)
        if durable:
            fsync_path(path.parent)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_write_text(path: str | os.PathLike, text: str, *, durable: bool = False, mode: int | None = None) -> Path:
    """``mode`` is set before the text is written (for secrets: 0o600 from the first byte)."""
    with atomic_path(path, durable=durable) as tmp:
        if mode is not None:
            os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode))
        tmp.write_text(text)
    return Path(path)


def atomic_write_bytes(path: str | os.PathLike, data: bytes, *, durable: bool = False) -> Path:
    with atomic_path(path, durable=durable) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def save_figure(fig, path: str | os.PathLike, dpi: int = 90) -> Path:
    """Save a matplotlib figure atomically and close it."""
    import matplotlib.pyplot as plt

    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=dpi)
    finally:
        plt.close(fig)
    return Path(path)


def temp_dir(path: str | os.PathLike) -> Path:
    """The temporary folder atomic_dir writes ``path`` in (``.NAME.tmp-PID``)."""
    path = Path(path)
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


@contextmanager
def atomic_dir(path: str | os.PathLike, *, replace: bool = True, durable: bool = False) -> Iterator[Path]:
    """Yields an empty temporary folder; on a clean exit it takes the place of ``path``.

    ``replace``: an existing ``path`` is swapped out (two renames; between them only ``.<name>.old-<pid>``
    exists, and :func:`recover_dir` finds it, so a crash there loses nothing). Without it only an empty
    folder may stand at ``path`` (immutable outputs such as snapshots). ``durable``: everything written is
    on the disk before the folder gets its name.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_dir(path)
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        yield tmp
        if durable:
            fsync_tree(tmp)
        if not replace:
            if path.exists():
                path.rmdir()  # OSError if anything is in it: only an empty folder may be replaced
            os.replace(tmp, path)
        else:
            old = path.with_name(f".{path.name}.old-{os.getpid()}")
            if path.exists():
                os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        if durable:
            fsync_path(path.parent)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def recover_dir(path: str | os.PathLike) -> Path | None:
    """``path`` if it exists, else the copy a crash between atomic_dir's renames left (or None)."""
    path = Path(path)
    if path.exists():
        return path
    olds = sorted(path.parent.glob(f".{path.name}.old-*"))
    return olds[-1] if olds else None
