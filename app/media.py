"""Episode video for the browser: one lossless PNG frame sheet per episode, read from its MCAP file.

Layout: one row per camera (in the episode's camera order), one column per frame, each tile
frame_width x frame_height. The page draws tiles on a canvas with smoothing off, so 64x64 frames
upscale crisply and stepping is frame-exact; PNG needs no video codec in the browser (Chromium's
H.264 support varies by build, and pip OpenCV cannot encode it). Sheets are cached on disk by the
episode file's content hash, so a sheet is made once and then served as a static file.
"""

from __future__ import annotations

import io
import threading
from collections import OrderedDict
from pathlib import Path

import numpy as np
from PIL import Image

from lorel.core.atomic import atomic_path

from lorel.data.episode import Episode as EpisodeData
from lorel.data.episode import EpisodeFileError, EpisodeReader, file_sha256


class EpisodeChangedError(EpisodeFileError):
    """The file on disk is no longer the one registered (its labels and cached sheet describe the old one)."""

    def __init__(self, path, expected: str, actual: str):
        super().__init__(path, f"changed on disk since it was registered (sha256 {expected[:12]} then, "
                               f"{actual[:12]} now); re-ingest it as a new episode")
        self.expected, self.actual = expected, actual


def sheet_array(ep: EpisodeData) -> np.ndarray:
    """(V*H, T*W, 3) uint8: camera rows, frame columns."""
    stacked = ep.stacked_frames()  # (V, T, H, W, 3)
    v, t, h, w, _ = stacked.shape
    return stacked.transpose(0, 2, 1, 3, 4).reshape(v * h, t * w, 3)


def sheet_png_bytes(ep: EpisodeData) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(sheet_array(ep)).save(buf, format="PNG", compress_level=6)
    return buf.getvalue()


def cache_path(cache_dir: Path, content_hash: str) -> Path:
    if len(content_hash) != 64 or any(c not in "0123456789abcdef" for c in content_hash):
        raise ValueError(f"not a sha256 content hash: {content_hash!r}")
    return Path(cache_dir) / "sheets" / content_hash[:2] / f"{content_hash}.png"


def write_sheet(cache_dir: Path, content_hash: str, ep: EpisodeData) -> Path:
    out = cache_path(cache_dir, content_hash)
    if out.is_file():
        return out
    # a sheet is served as immutable: never a name over bytes not yet on disk; requests may race for one
    with atomic_path(out, durable=True, unique=True) as tmp:
        tmp.write_bytes(sheet_png_bytes(ep))
    return out


def ensure_sheet(cache_dir: Path, content_hash: str, mcap_path: str) -> Path:
    """The cached sheet, made from the MCAP file on first use. Raises EpisodeFileError if the file is bad and
    EpisodeChangedError if its content is not ``content_hash``: a sheet is cached and served as immutable under
    that hash, so it must show exactly those bytes."""
    out = cache_path(cache_dir, content_hash)
    if out.is_file():
        return out
    with EpisodeReader(mcap_path) as r:
        ep = r.read()
    # Hashed after decoding: a file swapped in before the reader opened it shows here as well.
    try:
        actual = file_sha256(mcap_path)
    except OSError as exc:
        raise EpisodeFileError(mcap_path, f"cannot be read ({exc.strerror or exc})") from exc
    if actual != content_hash:
        raise EpisodeChangedError(mcap_path, content_hash, actual)
    return write_sheet(cache_dir, content_hash, ep)


class SheetMemory:
    """The most recently served sheets' bytes, up to max_bytes in all. A sheet is immutable under its content hash,
    so the bytes never go stale; keeping them saves the file's stat, open and reads (thread-pool hand-offs each in
    a file response) on the request that every label makes."""

    def __init__(self, max_bytes: int = 64 << 20):
        self.max_bytes, self.size = max_bytes, 0
        self._items: OrderedDict[str, bytes] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: str) -> bytes | None:
        with self._lock:
            data = self._items.get(key)
            if data is not None:
                self._items.move_to_end(key)
            return data

    def put(self, key: str, data: bytes) -> None:
        if len(data) > self.max_bytes:
            return
        with self._lock:
            old = self._items.pop(key, None)
            self.size += len(data) - (len(old) if old is not None else 0)
            self._items[key] = data
            while self.size > self.max_bytes:
                _, gone = self._items.popitem(last=False)
                self.size -= len(gone)


SHEETS = SheetMemory()


def sheet_in_memory(cache_dir: Path, content_hash: str, memory: SheetMemory = SHEETS) -> bytes | None:
    """The sheet's PNG bytes if they are in memory (no file is touched), else None."""
    return memory.get(_memory_key(cache_dir, content_hash))


def _memory_key(cache_dir: Path, content_hash: str) -> str:
    return str(cache_path(cache_dir, content_hash))  # per cache folder: two services in one process stay apart


def sheet_bytes(cache_dir: Path, content_hash: str, mcap_path: str, memory: SheetMemory = SHEETS) -> bytes:
    """The sheet's PNG bytes: from memory, else from the disk cache (made first if need be: ensure_sheet)."""
    data = sheet_in_memory(cache_dir, content_hash, memory)
    if data is None:
        data = Path(ensure_sheet(cache_dir, content_hash, mcap_path)).read_bytes()
        memory.put(_memory_key(cache_dir, content_hash), data)
    return data
