"""Data subcommands: collect, snapshot, import-hdf5, export-hdf5, episode-info, convert-ros2, import-lerobot,
export-lerobot."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _collect(args) -> int:
    from ..cli import print_json
    from .collect import CollectConfig, collect

    cfg = CollectConfig(out=args.out, episodes=args.episodes, seed=args.seed, workers=args.workers,
                        steps=args.steps, image_size=args.image_size, cameras=tuple(args.cameras),
                        mug_slides=args.mug_slides, eval_starts=args.eval_starts)
    summary = collect(cfg)  # a CollectError is a CLIError: one line, exit status 2
    print_json(summary)
    return 0


def _snapshot(args) -> int:
    from ..cli import CLIError, print_json
    from .snapshot import Snapshot, SnapshotError, snapshot_from_folder

    try:
        path, problems = snapshot_from_folder(args.episodes, args.out, drop_do_nothing=args.drop_do_nothing)
    except SnapshotError as exc:
        raise CLIError(str(exc)) from exc
    for p in problems:
        print(f"skipped: {p}")
    print_json(Snapshot(path).manifest)
    return 0


def _import(args) -> int:
    from ..cli import print_json
    from .hdf5io import import_hdf5

    print_json(import_hdf5(args.hdf5, args.labels, args.out, group=args.group))
    return 0


def _export(args) -> int:
    from ..cli import print_json
    from .hdf5io import export_hdf5

    print_json(export_hdf5(args.snapshot, args.out, group=args.group, robot_labels=args.robot_labels))
    return 0


def _info(args) -> int:
    from ..cli import print_json
    from .episode import EpisodeReader

    with EpisodeReader(args.file) as r:
        print_json({"file": str(Path(args.file)), "cameras": r.cameras, "frames": r.num_frames,
                    "steps": r.num_steps, "fps": r.fps, "metadata": r.metadata})
    return 0


def _convert_ros2(args) -> int:
    from ..cli import CLIError, print_json
    from .ros2 import Ros2BagError, convert_bags, options_from_args

    try:
        rep = convert_bags(args.bags, args.out, options_from_args(args), skip_bad=args.skip_bad)
    except Ros2BagError as exc:
        raise CLIError(str(exc)) from exc
    for p in rep["problems"]:
        print(f"skipped: {p}", file=sys.stderr)
    print_json(rep)
    return 1 if rep["problems"] and not rep["files"] else 0


def _import_lerobot(args) -> int:
    from ..cli import CLIError, print_json
    from .lerobot import LeRobotError, import_lerobot
    from .ros2 import Ros2BagError, parse_size

    try:
        print_json(import_lerobot(args.root, args.out, image_size=parse_size(args.image_size),
                                  keep_source=not args.no_source))
    except (LeRobotError, Ros2BagError) as exc:
        raise CLIError(str(exc)) from exc
    return 0


def _export_lerobot(args) -> int:
    from ..cli import CLIError, print_json
    from .lerobot import LeRobotError, export_lerobot
    from .snapshot import SnapshotError

    try:
        print_json(export_lerobot(args.snapshot, args.out, fps=args.fps, keep_flagged=args.keep_flagged,
                                  robot_type=args.robot_type))
    except (LeRobotError, SnapshotError) as exc:
        raise CLIError(str(exc)) from exc
    return 0


def _robot_bags(args) -> int:
    from ..cli import print_json
    from .robotsim import RobotSimConfig, simulate_robot_bags

    cfg = RobotSimConfig(out=args.out, episodes=args.episodes, seed=args.seed, steps=args.steps,
                         image_size=args.image_size, rate=args.rate)
    bags = simulate_robot_bags(cfg)
    print_json({"bags": len(bags), "out": args.out, "steps": cfg.steps, "cameras": list(cfg.cameras)})
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("collect", help="random-policy episodes to MCAP files (resumable, shardable by seed)")
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", default="data/episodes")
    p.add_argument("--seed", type=int, default=0, help="first seed; episode i uses seed+i")
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--cameras", nargs="+", default=["lorel_front"])
    p.add_argument("--mug-slides", choices=["limited", "unlimited"], default=None,
                   help="scene variant (docs/scene.md); default: the scene's default")
    p.add_argument("--eval-starts", type=float, default=0.0, metavar="SHARE",
                   help="share of episodes started at an evaluation task's start state instead of the collection "
                        "reset, a change of the paper's protocol recorded in each episode (docs/scene.md, "
                        "'Data protocol'); default 0: the protocol")
    p.set_defaults(func=_collect)

    p = sub.add_parser("snapshot", help="an immutable dataset snapshot from a folder of episodes")
    p.add_argument("--episodes", required=True, help="folder of .mcap episodes")
    p.add_argument("--out", required=True)
    p.add_argument("--drop-do-nothing", action="store_true")
    p.set_defaults(func=_snapshot)

    p = sub.add_parser("import-hdf5", help="original LOReL data.hdf5 + labels.csv -> MCAP episodes")
    p.add_argument("hdf5")
    p.add_argument("--labels", help="labels.csv (Episode Number, Text Description[ 1/2])")
    p.add_argument("--out", required=True)
    p.add_argument("--group", default="sim")
    p.set_defaults(func=_import)

    p = sub.add_parser("export-hdf5", help="snapshot -> original LOReL data.hdf5 + labels.csv")
    p.add_argument("snapshot")
    p.add_argument("--out", required=True)
    p.add_argument("--group", default="sim")
    p.add_argument("--robot-labels", action="store_true", help="write 'Text Description 1/2' columns")
    p.set_defaults(func=_export)

    p = sub.add_parser("episode-info", help="print an episode file's cameras, length and metadata")
    p.add_argument("file")
    p.set_defaults(func=_info)

    from .ros2 import add_arguments as ros2_arguments

    p = sub.add_parser("convert-ros2", help="ROS 2 bags (MCAP storage) -> episode files, sampled at a control rate")
    p.add_argument("bags", help="a bag folder, an .mcap file, or a folder of bags")
    p.add_argument("--out", required=True, help="folder for the episode files")
    ros2_arguments(p)
    p.set_defaults(func=_convert_ros2)

    p = sub.add_parser("import-lerobot", help="a LeRobot v3 dataset folder -> episode files (for annotation)")
    p.add_argument("root", help="the dataset folder (meta/info.json, data/, videos/)")
    p.add_argument("--out", required=True, help="folder for the episode files")
    p.add_argument("--image-size", default="64", help="model resolution, N or WxH (default 64)")
    p.add_argument("--no-source", action="store_true", help="do not keep the decoded video frames for annotators")
    p.set_defaults(func=_import_lerobot)

    p = sub.add_parser("export-lerobot", help="a labelled snapshot -> a LeRobot v3 dataset, instructions as tasks")
    p.add_argument("snapshot")
    p.add_argument("--out", required=True, help="new dataset folder")
    p.add_argument("--fps", type=int, help="default: the episodes' recording rate")
    p.add_argument("--keep-flagged", action="store_true", help="also export 'did nothing' / 'can't tell' labels")
    p.add_argument("--robot-type", help="info.json robot_type, e.g. franka")
    p.set_defaults(func=_export_lerobot)

    p = sub.add_parser("simulate-robot-bags", help="the paper's robot setting in simulation (4 cameras, 50 steps, "
                                                   "delta end-effector actions) as ROS 2 bags")
    p.add_argument("--out", required=True)
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--image-size", type=int, default=96, help="source resolution of the cameras")
    p.add_argument("--rate", type=float, default=10.0, help="control rate, Hz")
    p.set_defaults(func=_robot_bags)
