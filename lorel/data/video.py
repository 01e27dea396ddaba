"""Episodes as video files that browsers play: WebM with VP9, written by OpenCV.

Why this codec and writer: Debian's Chromium plays VP8/VP9 WebM; it refuses OpenCV's other encodable formats
(MPEG-4 part 2 'mp4v', MJPEG AVI: MediaError 4 when tried there), and the pip OpenCV build has no
H.264 encoder. PyAV could write H.264 too, but WebM/VP9 plays where it matters here, so OpenCV (already needed
for robot images) writes it; PyAV is used only for LeRobot's AV1 videos (lorel/data/lerobot.py). All cameras
are tiled into one picture so they stay in sync.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Sequence

import numpy as np

from ..core.atomic import atomic_path

from .episode import EpisodeReader

MIN_SIDE = 256  # small model frames are enlarged (pixel-exact) so the browser's own scaling does not blur them


def tile(views: Sequence[np.ndarray]) -> np.ndarray:
    """(T, H, W, 3) views of equal size -> (T, rows*H, cols*W, 3), row-major, as square as possible."""
    n = len(views)
    cols = math.ceil(math.sqrt(n))
    rows = math.ceil(n / cols)
    t, h, w, _ = views[0].shape
    out = np.zeros((t, rows * h, cols * w, 3), np.uint8)
    for i, v in enumerate(views):
        r, c = divmod(i, cols)
        out[:, r * h:(r + 1) * h, c * w:(c + 1) * w] = v
    return out


def write_webm(path: str | os.PathLike, frames: np.ndarray, fps: float) -> Path:
    """RGB uint8 (T, H, W, 3) -> VP9 WebM at ``path``, written atomically."""
    import cv2

    path = Path(path)
    t, h, w, _ = frames.shape
    if t == 0:
        raise ValueError("a video needs at least one frame")
    scale = max(1, MIN_SIDE // max(1, min(h, w)))
    h2, w2 = h * scale + (h * scale) % 2, w * scale + (w * scale) % 2  # the encoder wants even sides
    with atomic_path(path, unique=True) as tmp:  # unique: concurrent requests for one video
        wr = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"VP90"), float(fps), (w2, h2))
        try:
            if not wr.isOpened():
                raise RuntimeError("OpenCV cannot open a VP9 WebM writer (its FFmpeg lacks libvpx)")
            for f in frames:
                big = cv2.resize(f, (w2, h2), interpolation=cv2.INTER_NEAREST) if (h2, w2) != (h, w) else f
                wr.write(cv2.cvtColor(np.ascontiguousarray(big), cv2.COLOR_RGB2BGR))
        finally:
            wr.release()
    return path


def episode_views(path: str | os.PathLike, cameras: Sequence[str] | None = None, source: bool = True) -> np.ndarray:
    """An episode's frames, cameras tiled: from the recorded images where the file kept them for every chosen
    camera and ``source`` is on (smaller cameras are scaled up to the largest), else at the model resolution."""
    import cv2

    with EpisodeReader(path) as r:
        cams = list(cameras or r.cameras)
        unknown = [c for c in cams if c not in r.cameras]
        if unknown:
            raise KeyError(f"{path}: no camera {unknown[0]!r} (has {r.cameras})")
        res = r.source_resolution
        if source and all(c in res for c in cams):
            size = tuple(max((res[c] for c in cams), key=lambda wh: wh[0] * wh[1]))
            views = []
            for c in cams:
                imgs = [cv2.imdecode(np.frombuffer(r.source_frame(c, i)[1], np.uint8), cv2.IMREAD_COLOR)
                        for i in range(r.num_frames)]
                views.append(np.stack([cv2.cvtColor(b if tuple(res[c]) == size else
                                                    cv2.resize(b, size, interpolation=cv2.INTER_LINEAR),
                                                    cv2.COLOR_BGR2RGB) for b in imgs]))
            return tile(views)
        ep = r.read()
    return tile([ep.frames[c] for c in cams])


def episode_video(path: str | os.PathLike, out: str | os.PathLike, fps: float, cameras: Sequence[str] | None = None,
                  source: bool = True) -> Path:
    return write_webm(out, episode_views(path, cameras, source), fps)
