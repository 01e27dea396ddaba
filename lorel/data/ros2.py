"""ROS 2 bags (MCAP storage, CDR messages) -> LOReL episode files.

A bag is a rosbag2 folder (``metadata.yaml`` beside one or more ``*.mcap`` splits) or a lone ``.mcap`` file.
The user names which image topics are which cameras, optionally action and state topics, and a control rate;
every topic is sampled at the rate's ticks by taking the message nearest in time, and a tick with no message
within ``max_gap`` seconds is an error naming the bag, the topic and the time. Images are decoded and resized
with OpenCV (INTER_AREA, which averages source pixels and so does not alias when shrinking a 640x480 camera to
64x64); the recorded image is kept as it was (JPEG/PNG bytes, raw images as JPEG) on the episode's
``/camera/<name>/source`` topics so annotators can watch the source resolution (docs: lorel/data/episode.py).

Message types read as vectors (actions and states; several topics are concatenated in the order given):
``sensor_msgs/msg/JointState`` (position), ``geometry_msgs/msg/Twist`` and ``TwistStamped`` (linear xyz,
angular xyz), ``geometry_msgs/msg/Pose`` and ``PoseStamped`` (position xyz, orientation xyzw),
``std_msgs/msg/Float64MultiArray`` / ``Float32MultiArray`` (data), ``std_msgs/msg/Float64`` / ``Float32``
(data). Image types: ``sensor_msgs/msg/CompressedImage`` (jpeg, png) and ``sensor_msgs/msg/Image``
(rgb8, bgr8, rgba8, bgra8, mono8).

Time of a message: its ``header.stamp`` when the type has one and it is set, else the bag's log time.
Episodes: one per bag, or split at each message of a marker topic, or at gaps in the first camera longer
than ``split_gap`` seconds.
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..core.atomic import atomic_write_text, temp_sibling

from .episode import Episode, EpisodeReader, write_episode

_NS = 1_000_000_000
VECTOR_TYPES = ("sensor_msgs/msg/JointState", "geometry_msgs/msg/Twist", "geometry_msgs/msg/TwistStamped",
                "geometry_msgs/msg/Pose", "geometry_msgs/msg/PoseStamped", "std_msgs/msg/Float64MultiArray",
                "std_msgs/msg/Float32MultiArray", "std_msgs/msg/Float64", "std_msgs/msg/Float32")
IMAGE_TYPES = ("sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/Image")


class Ros2BagError(ValueError):
    """A bag that cannot become episodes; the message names the bag, and the topic and time where known."""


@dataclass
class Ros2Options:
    cameras: dict[str, str]  # camera name -> image topic
    rate: float  # control rate, Hz: one frame (and one action) per tick
    action_topics: list[str] = field(default_factory=list)
    state_topics: list[str] = field(default_factory=list)
    image_size: tuple[int, int] = (64, 64)  # (width, height) the models see
    max_gap: float | None = None  # seconds; default 1.5 control periods
    split_topic: str | None = None
    split_gap: float | None = None
    steps: int | None = None  # keep exactly this many actions (steps + 1 frames) from each episode's start
    keep_source: bool = True

    def __post_init__(self):
        if not self.cameras:
            raise Ros2BagError("name at least one camera (NAME=/image/topic)")
        if not self.rate or self.rate <= 0:
            raise Ros2BagError(f"the control rate must be positive, not {self.rate}")
        if self.split_topic and self.split_gap:
            raise Ros2BagError("split by a marker topic or by time gaps, not both")
        bad = [c for c in self.cameras if not re.fullmatch(r"[A-Za-z0-9_-]{1,40}", c)]
        if bad:
            raise Ros2BagError(f"camera names may use letters, digits, _ and - only: {bad}")

    @property
    def tolerance_ns(self) -> int:
        return int((self.max_gap if self.max_gap is not None else 1.5 / self.rate) * _NS)

    def fingerprint(self) -> str:
        return hashlib.sha256(json.dumps(asdict(self), sort_keys=True).encode()).hexdigest()[:16]


# --- finding bags --------------------------------------------------------------------------------------------

def find_bags(path: str | Path) -> list[tuple[str, list[Path]]]:
    """(bag name, its .mcap files in split order) for a bag folder, a lone .mcap, or a folder of either."""
    path = Path(path)
    if path.is_file():
        if path.suffix != ".mcap":
            raise Ros2BagError(f"{path}: not an .mcap file (ROS 2 bags must use MCAP storage)")
        return [(path.stem, [path])]
    if not path.is_dir():
        raise Ros2BagError(f"{path}: no such file or folder")
    bags: dict[Path, list[Path]] = {}
    for f in sorted(path.rglob("*.mcap")):
        if f.name.startswith("."):
            continue
        key = f.parent if (f.parent / "metadata.yaml").is_file() else f
        bags.setdefault(key, []).append(f)
    out = []
    for key, files in sorted(bags.items()):
        name = key.name if key.is_dir() else key.stem
        out.append((name, sorted(files, key=_split_index)))
    return out


def _split_index(f: Path):
    m = re.search(r"_(\d+)$", f.stem)
    return (int(m.group(1)) if m else -1, f.name)


# --- reading one bag -----------------------------------------------------------------------------------------

@dataclass
class _Topic:
    datatype: str
    times: list[int] = field(default_factory=list)
    msgs: list = field(default_factory=list)


def _stamp_ns(msg, log_time: int) -> int:
    h = getattr(msg, "header", None)
    st = getattr(h, "stamp", None)
    if st is not None:
        t = int(st.sec) * _NS + int(st.nanosec)
        if t > 0:
            return t
    return log_time


def read_topics(files: list[Path], topics: set[str]) -> tuple[dict[str, _Topic], dict[str, str]]:
    """Decoded messages of the wanted topics (sorted by time) and every topic's type in the bag."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    got: dict[str, _Topic] = {}
    types: dict[str, str] = {}
    for f in files:
        try:
            with open(f, "rb") as fh:
                reader = make_reader(fh, decoder_factories=[DecoderFactory()])
                summary = reader.get_summary()
                if summary is not None:
                    for ch in summary.channels.values():
                        sch = summary.schemas.get(ch.schema_id)
                        types[ch.topic] = sch.name if sch else ""
                for schema, channel, message, decoded in reader.iter_decoded_messages(topics=sorted(topics)):
                    t = got.setdefault(channel.topic, _Topic(schema.name if schema else ""))
                    types.setdefault(channel.topic, t.datatype)
                    t.times.append(_stamp_ns(decoded, message.log_time))
                    t.msgs.append(decoded)
        except Ros2BagError:
            raise
        except Exception as exc:  # the mcap readers raise several types for damaged or foreign files
            raise Ros2BagError(f"{f}: not a readable ROS 2 MCAP bag ({type(exc).__name__}: {exc})") from exc
    for t in got.values():
        order = np.argsort(np.asarray(t.times, np.int64), kind="stable")
        t.times = [t.times[i] for i in order]
        t.msgs = [t.msgs[i] for i in order]
    return got, types


def _vector(msg, datatype: str) -> np.ndarray:
    kind = datatype.split("/")[-1]
    if kind == "JointState":
        v = list(msg.position)
    elif kind in ("Twist", "TwistStamped"):
        tw = msg.twist if kind == "TwistStamped" else msg
        v = [tw.linear.x, tw.linear.y, tw.linear.z, tw.angular.x, tw.angular.y, tw.angular.z]
    elif kind in ("Pose", "PoseStamped"):
        p = msg.pose if kind == "PoseStamped" else msg
        v = [p.position.x, p.position.y, p.position.z,
             p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w]
    elif kind in ("Float64MultiArray", "Float32MultiArray"):
        v = list(msg.data)
    elif kind in ("Float64", "Float32"):
        v = [msg.data]
    else:
        raise KeyError(datatype)
    return np.asarray(v, np.float32)


def _vector_names(msg, datatype: str, topic: str) -> list[str]:
    kind = datatype.split("/")[-1]
    if kind == "JointState" and len(msg.name) == len(msg.position):
        return [f"{topic}:{n}" for n in msg.name]
    if kind in ("Twist", "TwistStamped"):
        return [f"{topic}:{a}" for a in ("vx", "vy", "vz", "wx", "wy", "wz")]
    if kind in ("Pose", "PoseStamped"):
        return [f"{topic}:{a}" for a in ("x", "y", "z", "qx", "qy", "qz", "qw")]
    return [f"{topic}[{i}]" for i in range(len(_vector(msg, datatype)))]


def decode_image(msg, datatype: str) -> tuple[np.ndarray, tuple[str, bytes]]:
    """(RGB uint8 array, (format, encoded bytes) as kept for annotators)."""
    import cv2

    if datatype.endswith("/CompressedImage"):
        fmt = str(msg.format).lower()
        kept = "png" if "png" in fmt else "jpeg" if ("jpeg" in fmt or "jpg" in fmt) else None
        if kept is None or "compresseddepth" in fmt:
            raise ValueError(f"compressed image format {msg.format!r} (jpeg and png are read)")
        data = bytes(msg.data)
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ValueError(f"the {kept} data does not decode")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), (kept, data)
    enc = str(msg.encoding).lower()
    chans = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1}.get(enc)
    if chans is None:
        raise ValueError(f"raw image encoding {msg.encoding!r} (rgb8, bgr8, rgba8, bgra8, mono8 are read)")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    buf = np.frombuffer(bytes(msg.data), np.uint8)
    if step < w * chans or len(buf) < h * step:
        raise ValueError(f"raw image data of {len(buf)} bytes does not hold {h} rows of {step} bytes")
    img = buf[:h * step].reshape(h, step)[:, :w * chans].reshape(h, w, chans)
    code = {"rgb8": None, "bgr8": cv2.COLOR_BGR2RGB, "rgba8": cv2.COLOR_RGBA2RGB, "bgra8": cv2.COLOR_BGRA2RGB,
            "mono8": cv2.COLOR_GRAY2RGB}[enc]
    rgb = np.ascontiguousarray(img if code is None else cv2.cvtColor(img, code))
    ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 92])
    return rgb, ("jpeg", jpg.tobytes())


def resize_area(rgb: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    import cv2

    if (rgb.shape[1], rgb.shape[0]) == tuple(size):
        return rgb
    return cv2.resize(rgb, tuple(size), interpolation=cv2.INTER_AREA)


def _fmt_t(t_ns: int, t0_ns: int) -> str:
    return f"{(t_ns - t0_ns) / _NS:.3f} s into the bag (stamp {t_ns // _NS}.{t_ns % _NS:09d})"


def _segments(bag: str, topics: dict[str, _Topic], opt: Ros2Options, t0: int) -> list[tuple[int, int]]:
    """[start, end) windows in ns, one per episode."""
    everything = (min(t.times[0] for t in topics.values()), max(t.times[-1] for t in topics.values()) + 1)
    if opt.split_topic:
        marks = topics[opt.split_topic].times
        bounds = sorted(set(marks))
        return [(a, b) for a, b in zip(bounds, bounds[1:] + [everything[1]])]
    if opt.split_gap:
        cam_times = np.asarray(topics[next(iter(opt.cameras.values()))].times, np.int64)
        cuts = np.nonzero(np.diff(cam_times) > opt.split_gap * _NS)[0]
        starts = [int(cam_times[0])] + [int(cam_times[i + 1]) for i in cuts]
        ends = [int(cam_times[i]) + 1 for i in cuts] + [int(cam_times[-1]) + 1]
        return list(zip(starts, ends))
    return [everything]


def _where(files: list[Path]) -> str:
    d = files[0].parent
    return str(d) if (d / "metadata.yaml").is_file() else str(files[0])


def _nearest(times: np.ndarray, ticks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index of the nearest message to each tick, and its distance in ns."""
    right = np.clip(np.searchsorted(times, ticks), 0, len(times) - 1)
    left = np.clip(right - 1, 0, len(times) - 1)
    pick = np.where(np.abs(times[left] - ticks) <= np.abs(times[right] - ticks), left, right)
    return pick, np.abs(times[pick] - ticks)


def _sample(bag: str, name: str, topic: _Topic, ticks: np.ndarray, tol: int, t0: int) -> np.ndarray:
    times = np.asarray(topic.times, np.int64)
    pick, dist = _nearest(times, ticks)
    bad = np.nonzero(dist > tol)[0]
    if len(bad):
        tk = int(ticks[bad[0]])
        before = times[times <= tk]
        after = times[times > tk]
        span = (f"; no message between {_fmt_t(int(before[-1]), t0) if len(before) else 'the start'} and "
                f"{_fmt_t(int(after[0]), t0) if len(after) else 'the end'}")
        raise Ros2BagError(f"bag {bag}: topic {name} has a gap at {_fmt_t(tk, t0)}: no message within "
                           f"{tol / _NS:.3f} s of the control tick{span}")
    return pick


def bag_episodes(bag: str, files: list[Path], opt: Ros2Options) -> list[Episode]:
    """Every episode of one bag (raises Ros2BagError naming the bag, the topic and the time)."""
    wanted = set(opt.cameras.values()) | set(opt.action_topics) | set(opt.state_topics)
    if opt.split_topic:
        wanted.add(opt.split_topic)
    topics, types = read_topics(files, wanted)
    name_only, bag = bag, _where(files)  # errors name the bag's path; file names use its name
    for name in sorted(wanted):
        if name not in topics:
            have = ", ".join(f"{k} ({v})" for k, v in sorted(types.items())) or "none"
            raise Ros2BagError(f"bag {bag}: no messages on topic {name} (topics in the bag: {have})")
    for cam, name in opt.cameras.items():
        if topics[name].datatype not in IMAGE_TYPES:
            raise Ros2BagError(f"bag {bag}: topic {name} for camera {cam} is {topics[name].datatype}, not one of "
                               f"{', '.join(IMAGE_TYPES)}")
    for name in opt.action_topics + opt.state_topics:
        if topics[name].datatype not in VECTOR_TYPES:
            raise Ros2BagError(f"bag {bag}: topic {name} is {topics[name].datatype}; supported action/state types: "
                               f"{', '.join(VECTOR_TYPES)}")
    t0 = min(t.times[0] for t in topics.values())
    period = int(round(_NS / opt.rate))
    data_topics = [n for n in wanted if n != opt.split_topic]
    episodes = []
    for k, (a, b) in enumerate(_segments(bag, topics, opt, t0)):
        split = opt.split_topic or opt.split_gap
        seg = f"{bag} (episode {k} from the split)" if split else bag
        key = f"{name_only}#{k}" if split else name_only
        starts, ends = [], []
        for n in data_topics:
            tt = np.asarray(topics[n].times, np.int64)
            inside = tt[(tt >= a) & (tt < b)]
            if not len(inside):
                raise Ros2BagError(f"bag {seg}: no messages on topic {n} between {_fmt_t(a, t0)} and "
                                   f"{_fmt_t(b, t0)}")
            starts.append(int(inside[0]))
            # The last frame needs no action after it: an action topic may end one period before the others.
            ends.append(int(inside[-1]) + (period if n in opt.action_topics else 0))
        start, end = max(starts), min(ends)
        # A last tick up to half a period past the end still has a nearest message (recorders' lags of a few ms
        # must not cost the last frame); the gap check below holds every tick to the tolerance.
        n_ticks = (end - start + period // 2) // period + 1 if end >= start else 0
        if opt.steps is not None:
            if n_ticks < opt.steps + 1:
                raise Ros2BagError(f"bag {seg}: {n_ticks} control ticks at {opt.rate:g} Hz from {_fmt_t(start, t0)}"
                                   f", fewer than the {opt.steps + 1} frames of {opt.steps} steps asked for")
            n_ticks = opt.steps + 1
        if n_ticks < 2:
            raise Ros2BagError(f"bag {seg}: the topics overlap for less than one control period "
                               f"(from {_fmt_t(start, t0)} to {_fmt_t(end, t0)})")
        ticks = start + period * np.arange(n_ticks, dtype=np.int64)
        episodes.append(_episode(seg, topics, opt, ticks, t0, files))
        episodes[-1].metadata["bag"] = key
    return episodes


def _episode(seg: str, topics: dict[str, _Topic], opt: Ros2Options, ticks: np.ndarray, t0: int,
             files: list[Path]) -> Episode:
    tol = opt.tolerance_ns
    frames, source, resolution = {}, {}, {}
    for cam, name in opt.cameras.items():
        tp = topics[name]
        imgs, kept = [], []
        for j, i in enumerate(_sample(seg, name, tp, ticks, tol, t0)):
            try:
                rgb, enc = decode_image(tp.msgs[i], tp.datatype)
            except ValueError as exc:
                raise Ros2BagError(f"bag {seg}: topic {name} at {_fmt_t(tp.times[i], t0)}: {exc}") from exc
            if resolution.setdefault(cam, [rgb.shape[1], rgb.shape[0]]) != [rgb.shape[1], rgb.shape[0]]:
                raise Ros2BagError(f"bag {seg}: topic {name} changes resolution at {_fmt_t(tp.times[i], t0)} "
                                   f"({resolution[cam]} -> {[rgb.shape[1], rgb.shape[0]]})")
            imgs.append(resize_area(rgb, opt.image_size))
            kept.append(enc)
        frames[cam] = np.stack(imgs)
        source[cam] = kept
    n = len(ticks)

    def vectors(names: list[str], count: int) -> tuple[np.ndarray, list[str]]:
        if not names:
            return np.zeros((count, 0), np.float32), []
        cols, labels = [], []
        for name in names:
            tp = topics[name]
            picks = _sample(seg, name, tp, ticks[:count], tol, t0)
            vs = [_vector(tp.msgs[i], tp.datatype) for i in picks]
            if len({len(v) for v in vs}) != 1:
                raise Ros2BagError(f"bag {seg}: topic {name} changes length between messages "
                                   f"({sorted({len(v) for v in vs})})")
            cols.append(np.stack(vs))
            labels += _vector_names(tp.msgs[picks[0]], tp.datatype, name)
        return np.concatenate(cols, axis=1), labels

    # Action t is what was commanded between frames t and t+1, so it is sampled at tick t like the frame.
    actions, action_names = vectors(opt.action_topics, n - 1)
    states, state_names = vectors(opt.state_topics, n)
    meta = {"source": "ros2", "bag_files": [str(f) for f in files], "camera_topics": opt.cameras,
            "action_topics": opt.action_topics, "state_topics": opt.state_topics, "action_names": action_names,
            "state_names": state_names, "control_rate_hz": opt.rate, "start_stamp_ns": int(ticks[0]),
            "ros2_options": opt.fingerprint()}
    if opt.keep_source:
        meta["source_resolution"] = resolution
    return Episode(frames=frames, actions=actions, states=states, metadata=meta,
                   source_frames=source if opt.keep_source else None)


# --- many bags -> a folder of episode files ------------------------------------------------------------------

def _key(seg: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", seg.replace("#", "_seg"))


def convert_bags(path: str | Path, out: str | Path, opt: Ros2Options, *, skip_bad: bool = False,
                 progress: bool = True) -> dict:
    """Write one episode file per bag (or per segment) into ``out``; resumable: files already written with the
    same options are kept. A bad bag raises Ros2BagError before anything of it is written, or, with
    ``skip_bad``, is listed under "problems" and the other bags go on."""
    bags = find_bags(path)
    if not bags:
        raise Ros2BagError(f"{path}: no .mcap bags found")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written, kept, problems = [], [], []
    for bag, files in tqdm(bags, desc="ros2 bags", unit="bag", disable=not progress):
        mark = out / f".{_key(bag)}.done"
        if mark.is_file() and json.loads(mark.read_text()).get("options") == opt.fingerprint():
            kept += json.loads(mark.read_text())["episodes"]
            continue
        try:
            eps = bag_episodes(bag, files, opt)
        except Ros2BagError as exc:
            if not skip_bad:
                raise
            problems.append(str(exc))
            continue
        names = []
        for ep in eps:
            target = out / f"{_key(ep.metadata['bag'])}.mcap"
            if target.exists():
                with EpisodeReader(target) as r:
                    if r.metadata.get("ros2_options") != opt.fingerprint():
                        raise Ros2BagError(f"{target}: already written from bag {bag} with other options; "
                                           f"convert into a new folder")
            else:
                write_episode(target, ep, fps=opt.rate)
            names.append(target.name)
        atomic_write_text(mark, json.dumps({"options": opt.fingerprint(), "episodes": names}))
        written += names
    return {"bags": len(bags), "episodes_written": len(written), "episodes_kept": len(kept), "out": str(out),
            "files": sorted(written + kept), "problems": problems}


def parse_camera(spec: str) -> tuple[str, str]:
    """'front=/cam/front/image_raw/compressed' -> ('front', '/cam/...')."""
    name, sep, topic = spec.partition("=")
    if not sep or not name or not topic.startswith("/"):
        raise Ros2BagError(f"camera {spec!r}: write NAME=/topic, e.g. front=/camera/front/image_raw/compressed")
    return name, topic


def parse_size(spec: str) -> tuple[int, int]:
    m = re.fullmatch(r"(\d+)(?:x(\d+))?", spec)
    if not m:
        raise Ros2BagError(f"image size {spec!r}: write N or WxH, e.g. 64 or 96x64")
    w = int(m.group(1))
    h = int(m.group(2) or w)
    if not (8 <= w <= 1024 and 8 <= h <= 1024):
        raise Ros2BagError(f"image size {spec!r}: each side from 8 to 1024")
    return w, h


# --- writing bags (simulated robot logs, tests) ----------------------------------------------------------------

# The ROS 2 interface definitions of the types written here, field lists only; a bag's schema record carries the
# type's definition followed by those of the types it uses, each after a line of '=' and a 'MSG: pkg/Type' line.
_DEFS = {
    "builtin_interfaces/Time": "int32 sec\nuint32 nanosec",
    "std_msgs/Header": "builtin_interfaces/Time stamp\nstring frame_id",
    "std_msgs/String": "string data",
    "std_msgs/MultiArrayDimension": "string label\nuint32 size\nuint32 stride",
    "std_msgs/MultiArrayLayout": "std_msgs/MultiArrayDimension[] dim\nuint32 data_offset",
    "std_msgs/Float64MultiArray": "std_msgs/MultiArrayLayout layout\nfloat64[] data",
    "sensor_msgs/CompressedImage": "std_msgs/Header header\nstring format\nuint8[] data",
    "sensor_msgs/Image": "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\n"
                         "uint8 is_bigendian\nuint32 step\nuint8[] data",
    "sensor_msgs/JointState": "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\n"
                              "float64[] effort",
    "geometry_msgs/Vector3": "float64 x\nfloat64 y\nfloat64 z",
    "geometry_msgs/Twist": "geometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular",
    "geometry_msgs/TwistStamped": "std_msgs/Header header\ngeometry_msgs/Twist twist",
}


def msgdef(datatype: str) -> str:
    """The concatenated definition of e.g. 'sensor_msgs/msg/CompressedImage' as rosbag2 stores it."""
    root = datatype.replace("/msg/", "/")
    order, todo = [], [root]
    while todo:
        t = todo.pop(0)
        if t in order:
            continue
        order.append(t)
        todo += [line.split()[0].rstrip("[]") for line in _DEFS[t].splitlines() if "/" in line.split()[0]]
    parts = [_DEFS[root]] + [f"{'=' * 80}\nMSG: {t}\n{_DEFS[t]}" for t in order[1:]]
    return "\n".join(parts) + "\n"


def stamp(t_ns: int) -> dict:
    return {"sec": int(t_ns // _NS), "nanosec": int(t_ns % _NS)}


class BagWriter:
    """A small rosbag2-shaped writer on top of mcap_ros2's own writer: ``<folder>/metadata.yaml`` and
    ``<folder>/<name>_0.mcap``; written under a temporary name and renamed when finished."""

    def __init__(self, folder: str | Path):
        from mcap_ros2.writer import Writer

        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.path = self.folder / f"{self.folder.name}_0.mcap"
        self._tmp = temp_sibling(self.path)  # written over several calls, renamed by close()
        self._fh = open(self._tmp, "wb")
        self._w = Writer(self._fh)
        self._schemas: dict[str, object] = {}
        self._counts: dict[str, tuple[str, int]] = {}
        self._span = [None, None]

    def write(self, topic: str, datatype: str, message: dict, t_ns: int) -> None:
        if datatype not in self._schemas:
            self._schemas[datatype] = self._w.register_msgdef(datatype, msgdef(datatype))
        self._w.write_message(topic, self._schemas[datatype], message, log_time=int(t_ns), publish_time=int(t_ns))
        self._counts[topic] = (datatype, self._counts.get(topic, (datatype, 0))[1] + 1)
        self._span = [t_ns if self._span[0] is None else min(self._span[0], t_ns), max(self._span[1] or 0, t_ns)]

    def close(self) -> Path:
        import os

        self._w.finish()
        self._fh.close()
        os.replace(self._tmp, self.path)
        topics = "".join(f"    - topic_metadata: {{name: {t}, type: {d}, serialization_format: cdr}}\n"
                         f"      message_count: {n}\n" for t, (d, n) in sorted(self._counts.items()))
        (self.folder / "metadata.yaml").write_text(
            "rosbag2_bagfile_information:\n  version: 5\n  storage_identifier: mcap\n"
            f"  relative_file_paths: [{self.path.name}]\n"
            f"  duration: {{nanoseconds: {(self._span[1] or 0) - (self._span[0] or 0)}}}\n"
            f"  starting_time: {{nanoseconds_since_epoch: {self._span[0] or 0}}}\n"
            f"  message_count: {sum(n for _, n in self._counts.values())}\n"
            f"  topics_with_message_count:\n{topics}")
        return self.path

    def __enter__(self):
        return self

    def __exit__(self, exc_type, *rest):
        if exc_type is None:
            self.close()
        else:
            self._fh.close()
            self._tmp.unlink(missing_ok=True)


def compressed_image_msg(rgb: np.ndarray, t_ns: int, frame_id: str, quality: int = 90) -> dict:
    import cv2

    ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    return {"header": {"stamp": stamp(t_ns), "frame_id": frame_id}, "format": "jpeg", "data": jpg.tobytes()}


def raw_image_msg(rgb: np.ndarray, t_ns: int, frame_id: str) -> dict:
    h, w, _ = rgb.shape
    return {"header": {"stamp": stamp(t_ns), "frame_id": frame_id}, "height": h, "width": w, "encoding": "rgb8",
            "is_bigendian": 0, "step": w * 3, "data": np.ascontiguousarray(rgb, np.uint8).tobytes()}


def float_array_msg(values) -> dict:
    v = [float(x) for x in values]
    return {"layout": {"dim": [{"label": "", "size": len(v), "stride": len(v)}], "data_offset": 0}, "data": v}


# --- command line (shared by `lorel convert-ros2` and `lorel ingest --format ros2`) ---------------------------

def add_arguments(p) -> None:
    g = p.add_argument_group("ROS 2 bags (MCAP storage)")
    g.add_argument("--camera", action="append", default=[], metavar="NAME=TOPIC",
                   help="an image topic (sensor_msgs/msg/CompressedImage or Image) and its camera name; repeat")
    g.add_argument("--rate", type=float, help="control rate in Hz: one frame and one action per tick")
    g.add_argument("--action-topic", action="append", default=[], metavar="TOPIC",
                   help="action topic(s), concatenated in order (JointState, Twist[Stamped], Float64MultiArray, ...)")
    g.add_argument("--state-topic", action="append", default=[], metavar="TOPIC", help="state topic(s), likewise")
    g.add_argument("--image-size", default="64", help="model resolution, N or WxH (default 64)")
    g.add_argument("--max-gap", type=float, help="seconds a topic may go without a message near a tick "
                                                 "(default 1.5 control periods)")
    g.add_argument("--split-topic", help="start a new episode at each message of this topic")
    g.add_argument("--split-gap", type=float, help="start a new episode where the first camera pauses this long (s)")
    g.add_argument("--steps", type=int, help="keep exactly this many steps from each episode's start")
    g.add_argument("--no-source", action="store_true", help="do not keep the recorded images for annotators")
    g.add_argument("--skip-bad", action="store_true", help="report a bad bag and go on with the others")


def options_from_args(args) -> Ros2Options:
    if not args.camera:
        raise Ros2BagError("name at least one camera: --camera NAME=/image/topic")
    if args.rate is None:
        raise Ros2BagError("give the control rate: --rate HZ")
    cams = dict(parse_camera(c) for c in args.camera)
    return Ros2Options(cameras=cams, rate=args.rate, action_topics=args.action_topic, state_topics=args.state_topic,
                       image_size=parse_size(args.image_size), max_gap=args.max_gap, split_topic=args.split_topic,
                       split_gap=args.split_gap, steps=args.steps, keep_source=not args.no_source)
