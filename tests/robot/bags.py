"""ROS 2 bags for the tests, written with mcap_ros2's own writer (CDR encoding is that package's, not ours)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

T0 = 1_700_000_000 * 1_000_000_000  # a realistic wall-clock stamp
NS = 1_000_000_000


@dataclass
class BagSpec:
    seconds: float = 3.0
    cam_hz: float = 30.0
    ctrl_hz: float = 10.0
    front_size: tuple[int, int] = (640, 480)  # (w, h), CompressedImage JPEG
    wrist_size: tuple[int, int] = (320, 240)  # raw Image rgb8
    gap: tuple[float, float] | None = None  # seconds (from, to) with no front images
    markers: list[float] = field(default_factory=list)  # seconds of /episode_start markers
    control_offset: float = 0.005  # the controller's messages lag the cameras by this much


def front_image(i: int, size) -> np.ndarray:
    """Frame i of the front camera: left half grey level 2*i, right half a fixed colour, plus texture."""
    w, h = size
    img = np.zeros((h, w, 3), np.uint8)
    img[:, : w // 2] = (2 * i) % 256
    img[:, w // 2:] = (30, 120, 200)
    img[::16, :, 1] = 255  # some high-frequency detail that the source keeps and 64x64 loses
    return img


def write_bag(folder: Path, spec: BagSpec = BagSpec()) -> dict:
    """A rosbag2 folder; returns what was written (per-topic times in ns and the front JPEG bytes)."""
    from lorel.data.ros2 import BagWriter, compressed_image_msg, float_array_msg, raw_image_msg, stamp

    out = {"front_t": [], "front_jpeg": [], "wrist_t": [], "ctrl_t": [], "folder": folder}
    with BagWriter(folder) as w:
        for i in range(int(spec.seconds * spec.cam_hz)):
            t = T0 + int(i * NS / spec.cam_hz)
            s = (t - T0) / NS
            if spec.gap is None or not (spec.gap[0] <= s < spec.gap[1]):
                m = compressed_image_msg(front_image(i, spec.front_size), t, "front")
                w.write("/camera/front/image_raw/compressed", "sensor_msgs/msg/CompressedImage", m, t)
                out["front_t"].append(t)
                out["front_jpeg"].append(m["data"])
            wrist = np.full((spec.wrist_size[1], spec.wrist_size[0], 3), i % 256, np.uint8)
            w.write("/camera/wrist/image_raw", "sensor_msgs/msg/Image", raw_image_msg(wrist, t, "wrist"), t)
            out["wrist_t"].append(t)
        for k in range(int(spec.seconds * spec.ctrl_hz) + 1):
            t = T0 + int(k * NS / spec.ctrl_hz + spec.control_offset * NS)
            w.write("/joint_states", "sensor_msgs/msg/JointState",
                    {"header": {"stamp": stamp(t), "frame_id": ""}, "name": ["j1", "j2", "j3"],
                     "position": [k, -k, 0.5 * k], "velocity": [], "effort": []}, t)
            w.write("/cmd_vel", "geometry_msgs/msg/Twist",
                    {"linear": {"x": 0.01 * k, "y": 0.0, "z": -0.01 * k}, "angular": {"x": 0.0, "y": 0.0, "z": 0.0}},
                    t)
            w.write("/gripper", "std_msgs/msg/Float64MultiArray", float_array_msg([k % 2]), t)
            out["ctrl_t"].append(t)
        for s in spec.markers:
            t = T0 + int(s * NS)
            w.write("/episode_start", "std_msgs/msg/String", {"data": f"start at {s}"}, t)
    return out


def options(**kw):
    from lorel.data.ros2 import Ros2Options

    base = dict(cameras={"front": "/camera/front/image_raw/compressed", "wrist": "/camera/wrist/image_raw"},
                rate=10.0, action_topics=["/cmd_vel", "/gripper"], state_topics=["/joint_states"])
    base.update(kw)
    return Ros2Options(**base)
