"""ROS 2 bags (MCAP storage) -> episodes: sampling at the control rate, OpenCV resizing, source images kept,
splits, and errors that name the bag, the topic and the time."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest

from lorel.data.episode import EpisodeReader
from lorel.data.ros2 import Ros2BagError, bag_episodes, convert_bags, find_bags, msgdef

from .bags import NS, T0, BagSpec, front_image, options, write_bag


def test_bag_becomes_one_episode_sampled_at_the_control_rate(tmp_path):
    info = write_bag(tmp_path / "bags" / "run1")
    rep = convert_bags(tmp_path / "bags", tmp_path / "eps", options(), progress=False)
    assert rep["files"] == ["run1.mcap"]
    with EpisodeReader(tmp_path / "eps" / "run1.mcap") as r:
        ep = r.read()
        assert r.cameras == ["front", "wrist"]
        assert r.fps == 10.0
        # Control messages start 5 ms after the cameras: the first tick is the last topic's first message;
        # the last tick may pass the cameras' end (2.967 s) by up to half a period (3.005 s).
        start = info["ctrl_t"][0]
        assert r.metadata["start_stamp_ns"] == start
        n = (info["front_t"][-1] - start + NS // 20) // (NS // 10) + 1
        assert r.num_frames == n == 31 and r.num_steps == n - 1
        assert ep.frames["front"].shape == (n, 64, 64, 3)
        assert r.source_resolution == {"front": [640, 480], "wrist": [320, 240]}
        for k in (0, 7, n - 1):
            tick = start + k * NS // 10
            i = int(np.argmin(np.abs(np.asarray(info["front_t"]) - tick)))
            fmt, data = r.source_frame("front", k)
            assert fmt == "jpeg" and data == info["front_jpeg"][i]  # the recorded bytes, untouched
            src = cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
            assert src.shape == (480, 640, 3)
            np.testing.assert_array_equal(ep.frames["front"][k], cv2.resize(src, (64, 64), interpolation=cv2.INTER_AREA))
            # The raw wrist camera's frame i is uniformly i: the nearest message was taken.
            assert (ep.frames["wrist"][k] == i).all()
            fmt, data = r.source_frame("wrist", k)
            assert fmt == "jpeg" and cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR).shape == (240, 320, 3)
        # Actions: Twist (6) then the gripper array (1); states: the three joints, with their names.
        np.testing.assert_allclose(ep.actions[3], [0.03, 0, -0.03, 0, 0, 0, 1], atol=1e-6)
        np.testing.assert_allclose(ep.states[4], [4, -4, 2])
        assert r.metadata["state_names"] == ["/joint_states:j1", "/joint_states:j2", "/joint_states:j3"]
        assert r.metadata["action_names"][:3] == ["/cmd_vel:vx", "/cmd_vel:vy", "/cmd_vel:vz"]
        assert r.metadata["action_names"][6] == "/gripper[0]"


def test_area_interpolation_averages_instead_of_aliasing(tmp_path):
    """Thin bright lines every 16 rows of the 480-row source survive as a faint average at 64x64 (area),
    where nearest-neighbour sampling would hit or miss them."""
    write_bag(tmp_path / "b")
    with EpisodeReader(convert_bags(tmp_path / "b", tmp_path / "e", options(), progress=False)["out"] +
                       "/b.mcap") as r:
        right = r.read().frames["front"][0][:, 40:, 1].astype(int)
    assert 120 < right.mean() < 255 and right.std() < 25  # green 120 plus the lines' share, evenly spread
    src = front_image(0, (640, 480))
    nearest = cv2.resize(src, (64, 64), interpolation=cv2.INTER_NEAREST)[:, 40:, 1].astype(int)
    assert nearest.std() > right.std()


def test_lone_mcap_file_written_by_the_package_writer(tmp_path):
    from mcap_ros2.writer import Writer

    path = tmp_path / "plain.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        img = w.register_msgdef("sensor_msgs/msg/CompressedImage", msgdef("sensor_msgs/msg/CompressedImage"))
        arr = w.register_msgdef("std_msgs/msg/Float64MultiArray", msgdef("std_msgs/msg/Float64MultiArray"))
        for i in range(25):
            t = T0 + i * NS // 5
            ok, jpg = cv2.imencode(".jpg", np.full((48, 80, 3), 10 * i, np.uint8))
            w.write_message("/cam", img, {"header": {"stamp": {"sec": 0, "nanosec": 0}, "frame_id": "c"},
                                          "format": "jpeg", "data": jpg.tobytes()}, log_time=t)
            w.write_message("/act", arr, {"layout": {"dim": [], "data_offset": 0}, "data": [i, 2 * i]}, log_time=t)
        w.finish()
    assert find_bags(path) == [("plain", [path])]
    # Header stamps of zero: the log time is used.
    (ep,) = bag_episodes("plain", [path], options(cameras={"c": "/cam"}, rate=5, action_topics=["/act"],
                                                  state_topics=[], image_size=(32, 16)))
    assert ep.frames["c"].shape == (25, 16, 32, 3) and ep.actions.shape == (24, 2) and ep.states.shape == (25, 0)
    np.testing.assert_allclose(ep.actions[:, 1], 2 * np.arange(24))
    assert ep.metadata["source_resolution"] == {"c": [80, 48]}


def test_missing_topic_names_the_bag_and_the_topic(tmp_path):
    write_bag(tmp_path / "bags" / "run1")
    with pytest.raises(Ros2BagError) as e:
        convert_bags(tmp_path / "bags", tmp_path / "eps", options(state_topics=["/tf_missing"]), progress=False)
    msg = str(e.value)
    assert str(tmp_path / "bags" / "run1") in msg and "/tf_missing" in msg and "/joint_states" in msg
    assert not list((tmp_path / "eps").glob("*.mcap"))  # nothing half-written


def test_gap_names_the_bag_the_topic_and_the_time(tmp_path):
    write_bag(tmp_path / "bags" / "run2", BagSpec(gap=(1.2, 1.8)))
    with pytest.raises(Ros2BagError) as e:
        convert_bags(tmp_path / "bags", tmp_path / "eps", options(), progress=False)
    msg = str(e.value)
    assert "run2" in msg and "/camera/front/image_raw/compressed" in msg and "gap" in msg
    # The first tick without a front image within 0.15 s is at 1.405 s; the images stop at 1.167 s.
    assert "1.405 s into the bag" in msg and "1.167 s" in msg and "1.800 s" in msg
    # A larger tolerance lets the same bag through.
    rep = convert_bags(tmp_path / "bags", tmp_path / "eps2", options(max_gap=0.5), progress=False)
    assert rep["episodes_written"] == 1


def test_split_by_marker_topic_and_by_gap(tmp_path):
    write_bag(tmp_path / "m" / "long", BagSpec(seconds=6.0, markers=[0.0, 2.0, 4.0]))
    eps = bag_episodes("long", sorted((tmp_path / "m" / "long").glob("*.mcap")),
                       options(split_topic="/episode_start", steps=15))
    assert len(eps) == 3 and [e.metadata["bag"] for e in eps] == ["long#0", "long#1", "long#2"]
    assert all(len(e.states) == 16 and len(e.actions) == 15 for e in eps)
    # Each episode starts at its marker's first control tick: joint position k = 10 * seconds.
    assert [e.states[0][0] for e in eps] == [0, 20, 40]

    write_bag(tmp_path / "g" / "gappy", BagSpec(seconds=6.0, gap=(2.5, 3.5)))
    eps = bag_episodes("gappy", sorted((tmp_path / "g" / "gappy").glob("*.mcap")), options(split_gap=0.5))
    assert len(eps) == 2
    assert eps[0].states[0][0] == 0 and eps[1].states[0][0] == 35
    # Too few ticks for the steps asked for: an error with the bag and the split episode.
    with pytest.raises(Ros2BagError, match=r"episode 0 from the split.*fewer than the 41 frames"):
        bag_episodes("gappy", sorted((tmp_path / "g" / "gappy").glob("*.mcap")), options(split_gap=0.5, steps=40))


def test_unsupported_types_are_refused_with_the_list(tmp_path):
    write_bag(tmp_path / "b" / "r", BagSpec(markers=[0.0]))
    files = sorted((tmp_path / "b" / "r").glob("*.mcap"))
    with pytest.raises(Ros2BagError, match=r"/episode_start is std_msgs/msg/String; supported .*JointState"):
        bag_episodes("r", files, options(action_topics=["/episode_start"]))
    with pytest.raises(Ros2BagError, match=r"camera x is sensor_msgs/msg/JointState"):
        bag_episodes("r", files, options(cameras={"x": "/joint_states"}))


def test_convert_is_resumable_and_refuses_other_options_over_old_files(tmp_path):
    write_bag(tmp_path / "bags" / "a")
    write_bag(tmp_path / "bags" / "b")
    first = convert_bags(tmp_path / "bags", tmp_path / "eps", options(), progress=False)
    assert first["episodes_written"] == 2
    again = convert_bags(tmp_path / "bags", tmp_path / "eps", options(), progress=False)
    assert again["episodes_written"] == 0 and again["episodes_kept"] == 2
    with pytest.raises(Ros2BagError, match="other options"):
        convert_bags(tmp_path / "bags", tmp_path / "eps", options(rate=5.0), progress=False)


def test_cli_ingest_ros2_into_the_store(tmp_path):
    write_bag(tmp_path / "bags" / "run1")
    write_bag(tmp_path / "bags" / "run2")
    base = [sys.executable, "-m", "lorel", "ingest", str(tmp_path / "bags"), "--format", "ros2", "--data-dir",
            str(tmp_path / "data"), "--dataset", "robot", "--rate", "10", "--camera",
            "front=/camera/front/image_raw/compressed", "--camera", "wrist=/camera/wrist/image_raw",
            "--action-topic", "/cmd_vel", "--action-topic", "/gripper", "--state-topic", "/joint_states"]
    subprocess.run([sys.executable, "-m", "lorel", "db", "upgrade", "--data-dir", str(tmp_path / "data")],
                   check=True, capture_output=True)
    env = {k: v for k, v in os.environ.items() if k != "LOREL_EPISODES_ROOT"}  # the default root: DATA/episodes
    r = subprocess.run(base, capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert rep["added"] == 2 and rep["dataset"] == "robot" and not rep["problems"]
    converted = tmp_path / "data" / "episodes" / "ros2" / "robot"
    assert sorted(p.name for p in converted.glob("*.mcap")) == ["run1.mcap", "run2.mcap"]
    bad = subprocess.run(base[:-2] + ["--state-topic", "/nope"], capture_output=True, text=True, env=env)
    assert bad.returncode == 2 and "no messages on topic /nope" in bad.stderr and "run1" in bad.stderr
    usage = subprocess.run(base[:9], capture_output=True, text=True)
    assert usage.returncode == 2 and "--camera NAME=/image/topic" in usage.stderr


def test_skip_bad_reports_the_bad_bag_and_converts_the_rest(tmp_path):
    write_bag(tmp_path / "bags" / "good")
    write_bag(tmp_path / "bags" / "broken", BagSpec(gap=(1.0, 2.0)))
    rep = convert_bags(tmp_path / "bags", tmp_path / "eps", options(), skip_bad=True, progress=False)
    assert rep["files"] == ["good.mcap"] and len(rep["problems"]) == 1 and "broken" in rep["problems"][0]
    r = subprocess.run([sys.executable, "-m", "lorel", "convert-ros2", str(tmp_path / "bags"), "--out",
                        str(tmp_path / "cli"), "--rate", "10", "--camera", "front=/camera/front/image_raw/compressed",
                        "--skip-bad"], capture_output=True, text=True)
    assert r.returncode == 0 and "skipped: bag" in r.stderr and "broken" in r.stderr
    assert json.loads(r.stdout)["files"] == ["good.mcap"]
