"""Simulated data shaped like the paper's robot setting, recorded as ROS 2 bags (docs: lorel/data/ros2.py).

The paper's real-robot data: four cameras, 50-step episodes, delta end-effector actions and a grasp command,
two crowd annotations an episode. Here the tabletop simulator plays the robot: four fixed cameras render at a
source resolution above the model's, a uniform random policy moves the hand, and each episode is written the
way a ROS 2 recorder would log it: images as sensor_msgs/msg/CompressedImage (JPEG) at the control ticks, the
joint state a millisecond later, the commanded action (dx, dy, dz, unused, grasp) five milliseconds after the
frame, with wall-clock stamps. No labels go into the bags: annotators provide them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from .ros2 import BagWriter, compressed_image_msg, float_array_msg, stamp

ROBOT_CAMERAS = ("lorel_front", "lorel_right", "lorel_top", "lorel_side")
ACTION_TOPIC = "/franka/delta_ee"
STATE_TOPIC = "/joint_states"
_NS = 1_000_000_000


def camera_topic(cam: str) -> str:
    return f"/{cam}/image_raw/compressed"


@dataclass
class RobotSimConfig:
    out: str
    episodes: int = 8
    seed: int = 0
    steps: int = 50
    image_size: int = 96  # source resolution of the simulated cameras
    rate: float = 10.0  # control rate, Hz
    cameras: tuple[str, ...] = ROBOT_CAMERAS


def ingest_options(cfg: RobotSimConfig, image_size: int = 64):
    """The Ros2Options that read these bags back: every camera, the action and joint-state topics, 50 steps."""
    from .ros2 import Ros2Options

    return Ros2Options(cameras={c.removeprefix("lorel_"): camera_topic(c) for c in cfg.cameras}, rate=cfg.rate,
                       action_topics=[ACTION_TOPIC], state_topics=[STATE_TOPIC],
                       image_size=(image_size, image_size), steps=cfg.steps)


def simulate_robot_bags(cfg: RobotSimConfig, progress: bool = True) -> list[Path]:
    """One bag folder per episode (seed cfg.seed + i); bags already written are kept, so a rerun resumes."""
    from ..envs.tabletop import STATE_NAMES, LorelTabletopEnv
    from .collect import rollout_random

    out = Path(cfg.out)
    env = None
    bags = []
    t_start = 1_700_000_000 * _NS
    period = int(round(_NS / cfg.rate))
    try:
        for i in tqdm(range(cfg.episodes), desc="robot bags", unit="ep", disable=not progress):
            seed = cfg.seed + i
            folder = out / f"robot_{seed:06d}"
            if (folder / "metadata.yaml").is_file():
                bags.append(folder)
                continue
            if env is None:
                env = LorelTabletopEnv(image_size=cfg.image_size, cameras=cfg.cameras, max_episode_steps=cfg.steps)
            ep = rollout_random(env, seed, cfg.steps)
            t0 = t_start + i * 3600 * _NS  # one recording an hour
            with BagWriter(folder) as w:
                for k in range(len(ep.states)):
                    t = t0 + k * period
                    for cam in cfg.cameras:
                        w.write(camera_topic(cam), "sensor_msgs/msg/CompressedImage",
                                compressed_image_msg(ep.frames[cam][k], t, cam), t)
                    w.write(STATE_TOPIC, "sensor_msgs/msg/JointState",
                            {"header": {"stamp": stamp(t + _NS // 1000), "frame_id": ""}, "name": list(STATE_NAMES),
                             "position": [float(x) for x in ep.states[k]], "velocity": [], "effort": []},
                            t + _NS // 1000)
                    if k < len(ep.actions):
                        w.write(ACTION_TOPIC, "std_msgs/msg/Float64MultiArray", float_array_msg(ep.actions[k]),
                                t + 5 * _NS // 1000)
            bags.append(folder)
    finally:
        if env is not None:
            env.close()
    return bags
