"""Episode files in MCAP: one writer, one reader.

Layout (``lorel-episode/1``), every message JSON-encoded with a JSON schema:

- ``/camera/<name>/image``  ``foxglove.CompressedImage`` (PNG), one per frame;
- ``/state``   ``lorel.State``  ``{"step": int, "timestamp": {...}, "qpos": [float]}``, one per frame;
- ``/action``  ``lorel.Action`` ``{"step": int, "timestamp": {...}, "action": [float]}``, one per step;
- optional ``/camera/<name>/source``  ``foxglove.CompressedImage`` (JPEG or PNG), one per frame: the
  recording's own resolution (robot logs), for annotators; metadata ``source_resolution`` maps camera ->
  [width, height]. Training never reads these;
- metadata record ``lorel.episode``: format, source, env_id, seed, cameras (JSON list),
  frames, steps, fps, state_names (JSON list), plus any extra string fields.

Frame ``t`` is logged at ``t / fps`` seconds; action ``t`` is applied between
frames ``t`` and ``t + 1`` and shares frame ``t``'s time stamp. A collected
episode of ``steps`` actions has ``steps + 1`` frames (the reset frame first).
Files are written with chunk indexes and a summary so a reader can seek to
one frame, and are written atomically (temp file + rename).
"""

from __future__ import annotations

import base64
import hashlib
import io
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

from ..core.atomic import atomic_path

FORMAT = "lorel-episode/1"
METADATA_NAME = "lorel.episode"
STATE_TOPIC = "/state"
ACTION_TOPIC = "/action"
_NS = 1_000_000_000


class EpisodeFileError(ValueError):
    """A file that is not a complete, valid LOReL episode log."""

    def __init__(self, path, problem: str):
        super().__init__(f"{path}: {problem}")
        self.path = str(path)
        self.problem = problem


def image_topic(camera: str) -> str:
    return f"/camera/{camera}/image"


def source_topic(camera: str) -> str:
    return f"/camera/{camera}/source"


_TIME_SCHEMA = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}
COMPRESSED_IMAGE_SCHEMA = {
    "title": "foxglove.CompressedImage",
    "description": "A compressed image",
    "type": "object",
    "properties": {
        "timestamp": _TIME_SCHEMA,
        "frame_id": {"type": "string"},
        "data": {"type": "string", "contentEncoding": "base64"},
        "format": {"type": "string"},
    },
}
STATE_SCHEMA = {
    "title": "lorel.State",
    "description": "Simulator or robot state at one frame (qpos layout in the episode metadata)",
    "type": "object",
    "properties": {"step": {"type": "integer"}, "timestamp": _TIME_SCHEMA,
                   "qpos": {"type": "array", "items": {"type": "number"}}},
}
ACTION_SCHEMA = {
    "title": "lorel.Action",
    "description": "Action applied after the frame of the same step",
    "type": "object",
    "properties": {"step": {"type": "integer"}, "timestamp": _TIME_SCHEMA,
                   "action": {"type": "array", "items": {"type": "number"}}},
}


@dataclass
class Episode:
    frames: dict[str, np.ndarray]  # camera -> (T, H, W, 3) uint8
    actions: np.ndarray  # (T_a, A) float32
    states: np.ndarray  # (T, S) float32
    metadata: dict = field(default_factory=dict)
    # camera -> one encoded image per frame, (format "jpeg"/"png", bytes), at the source resolution
    source_frames: dict[str, list[tuple[str, bytes]]] | None = None

    @property
    def cameras(self) -> list[str]:
        return list(self.frames)

    def stacked_frames(self) -> np.ndarray:
        """(V, T, H, W, 3) in camera order."""
        return np.stack([self.frames[c] for c in self.cameras])


def _png(img: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def _stamp(t_ns: int) -> dict:
    return {"sec": t_ns // _NS, "nsec": t_ns % _NS}


def write_episode(path: str | os.PathLike, episode: Episode, fps: float = 80.0) -> str:
    """Write atomically; returns the sha256 of the file written."""
    from mcap.writer import CompressionType, Writer

    path = Path(path)
    frames = {c: np.ascontiguousarray(f, np.uint8) for c, f in episode.frames.items()}
    if not frames:
        raise ValueError("an episode needs at least one camera")
    n = len(episode.states)
    for c, f in frames.items():
        if f.ndim != 4 or f.shape[0] != n or f.shape[-1] != 3:
            raise ValueError(f"camera {c}: frames {f.shape} do not match {n} states of (H, W, 3)")
    if len(episode.actions) > n:
        raise ValueError("more actions than frames")
    source = episode.source_frames or {}
    for c, imgs in source.items():
        if c not in frames or len(imgs) != n:
            raise ValueError(f"source frames of camera {c}: {len(imgs)} for {n} frames of cameras {list(frames)}")
    meta = {k: (v if isinstance(v, str) else json.dumps(v)) for k, v in episode.metadata.items()}
    meta.update(format=FORMAT, cameras=json.dumps(list(frames)), frames=str(n),
                steps=str(len(episode.actions)), fps=str(fps))
    dt = int(round(_NS / fps))
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            w = Writer(fh, chunk_size=64 * 1024, compression=CompressionType.ZSTD)
            w.start(profile="", library="lorel")
            js = lambda s: json.dumps(s).encode()  # noqa: E731
            img_schema = w.register_schema("foxglove.CompressedImage", "jsonschema", js(COMPRESSED_IMAGE_SCHEMA))
            chans = {c: w.register_channel(image_topic(c), "json", img_schema) for c in frames}
            src_chans = {c: w.register_channel(source_topic(c), "json", img_schema) for c in source}
            st = w.register_channel(STATE_TOPIC, "json", w.register_schema("lorel.State", "jsonschema",
                                                                             js(STATE_SCHEMA)))
            ac = w.register_channel(ACTION_TOPIC, "json", w.register_schema("lorel.Action", "jsonschema",
                                                                              js(ACTION_SCHEMA)))
            seq = 0
            for t in range(n):
                ts = t * dt
                for c, f in frames.items():
                    msg = {"timestamp": _stamp(ts), "frame_id": c, "format": "png",
                           "data": base64.b64encode(_png(f[t])).decode()}
                    w.add_message(chans[c], ts, json.dumps(msg).encode(), ts, seq)
                    seq += 1
                for c, imgs in source.items():
                    fmt, data = imgs[t]
                    msg = {"timestamp": _stamp(ts), "frame_id": c, "format": fmt,
                           "data": base64.b64encode(data).decode()}
                    w.add_message(src_chans[c], ts, json.dumps(msg).encode(), ts, seq)
                    seq += 1
                w.add_message(st, ts, json.dumps({"step": t, "timestamp": _stamp(ts),
                                                  "qpos": [float(x) for x in episode.states[t]]}).encode(), ts, seq)
                seq += 1
                if t < len(episode.actions):
                    w.add_message(ac, ts, json.dumps({"step": t, "timestamp": _stamp(ts),
                                                      "action": [float(x) for x in episode.actions[t]]}).encode(),
                                  ts, seq)
                    seq += 1
            w.add_metadata(METADATA_NAME, meta)
            w.finish()
            fh.flush()
            os.fsync(fh.fileno())
        digest = file_sha256(tmp)
    return digest


def file_sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _decode_png(b64: str) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(base64.b64decode(b64))).convert("RGB"))


class EpisodeReader:
    """Random access to one episode file through its summary and chunk indexes."""

    def __init__(self, path: str | os.PathLike):
        from mcap.reader import make_reader

        self.path = Path(path)
        if not self.path.is_file():
            raise EpisodeFileError(path, "no such file")
        self._fh = open(self.path, "rb")
        try:
            self._reader = make_reader(self._fh)
            summary = self._reader.get_summary()
            if summary is None or not summary.chunk_indexes:
                raise EpisodeFileError(path, "no summary/chunk index (truncated or not written by a finished writer)")
            meta = {m.name: dict(m.metadata) for m in self._reader.iter_metadata()}
        except EpisodeFileError:
            self._fh.close()
            raise
        except Exception as exc:  # mcap raises several types for damaged files
            self._fh.close()
            raise EpisodeFileError(path, f"not a readable MCAP file ({type(exc).__name__}: {exc})") from exc
        if METADATA_NAME not in meta:
            self._fh.close()
            raise EpisodeFileError(path, f"MCAP file lacks the '{METADATA_NAME}' metadata record")
        m = meta[METADATA_NAME]
        self.metadata = {k: _maybe_json(v) for k, v in m.items()}
        self.cameras: list[str] = list(self.metadata["cameras"])
        self.num_frames = int(self.metadata["frames"])
        self.num_steps = int(self.metadata["steps"])
        self.fps = float(self.metadata["fps"])
        self._dt = int(round(_NS / self.fps))

    def close(self):
        self._fh.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _messages(self, topics, start=None, end=None):
        try:
            for _, channel, msg in self._reader.iter_messages(topics=topics, starting_at=start, ending_before=end):
                yield channel.topic, json.loads(msg.data)
        except EpisodeFileError:
            raise
        except Exception as exc:
            raise EpisodeFileError(self.path, f"damaged data ({type(exc).__name__}: {exc})") from exc

    def frame(self, camera: str, index: int) -> np.ndarray:
        if camera not in self.cameras:
            raise KeyError(f"{self.path}: no camera {camera!r} (has {self.cameras})")
        return _decode_png(self._image_message(image_topic(camera), index)["data"])

    def _image_message(self, topic: str, index: int) -> dict:
        if not 0 <= index < self.num_frames:
            raise IndexError(f"{self.path}: frame {index} out of range 0..{self.num_frames - 1}")
        t = index * self._dt
        for _, msg in self._messages([topic], t, t + 1):
            return msg
        raise EpisodeFileError(self.path, f"frame {index} missing on {topic}")

    @property
    def source_resolution(self) -> dict[str, list[int]]:
        """camera -> [width, height] of the recorded images, for the cameras that kept them."""
        return dict(self.metadata.get("source_resolution") or {})

    def source_frame(self, camera: str, index: int) -> tuple[str, bytes]:
        """One recorded image as stored, (format, encoded bytes); raises KeyError without a source."""
        if camera not in self.source_resolution:
            raise KeyError(f"{self.path}: camera {camera!r} kept no source images")
        msg = self._image_message(source_topic(camera), index)
        return msg["format"], base64.b64decode(msg["data"])

    def read(self) -> Episode:
        frames = {c: [None] * self.num_frames for c in self.cameras}
        states = [None] * self.num_frames
        actions = [None] * self.num_steps
        topic_cam = {image_topic(c): c for c in self.cameras}
        dt = self._dt
        for topic, msg in self._messages(list(topic_cam) + [STATE_TOPIC, ACTION_TOPIC]):
            if topic == STATE_TOPIC:
                states[msg["step"]] = msg["qpos"]
            elif topic == ACTION_TOPIC:
                actions[msg["step"]] = msg["action"]
            else:
                ts = msg["timestamp"]
                frames[topic_cam[topic]][round((ts["sec"] * _NS + ts["nsec"]) / dt)] = _decode_png(msg["data"])
        missing = [name for name, seq in [("states", states), ("actions", actions)] + list(frames.items())
                   if any(x is None for x in seq)]
        if missing:
            raise EpisodeFileError(self.path, f"incomplete episode: missing messages in {missing}")
        return Episode(
            frames={c: np.stack(f) for c, f in frames.items()},
            actions=np.asarray(actions, np.float32).reshape(self.num_steps, -1),
            states=np.asarray(states, np.float32),
            metadata=self.metadata,
        )


def _maybe_json(v: str):
    try:
        return json.loads(v)
    except (ValueError, TypeError):
        return v


def read_episode(path) -> Episode:
    with EpisodeReader(path) as r:
        return r.read()
