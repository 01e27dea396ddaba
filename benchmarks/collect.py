"""Collection throughput: our collector against a naive loop, measured in one run.

- naive: one process, the scene's default render settings (4096 shadow map,
  4x multisampling, 640x480 offscreen buffer), render after every step,
  episodes written with the same MCAP writer;
- ours: `lorel.data.collect` with all workers (fast render settings);
- raw: the single-frame render rate of the fast settings in one process,
  times the number of cores: the ceiling collection can approach.

    python benchmarks/collect.py --episodes 100 --naive-episodes 4
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time

os.environ.setdefault("MUJOCO_GL", "egl")


from lorel.data.collect import CollectConfig, collect, rollout_random  # noqa: E402
from lorel.data.episode import write_episode  # noqa: E402
from lorel.envs import LorelTabletopEnv  # noqa: E402

STEPS = 20


def naive_fps(episodes: int, out: str) -> float:
    env = LorelTabletopEnv(fast_render=False)
    t0 = time.perf_counter()
    for s in range(episodes):
        write_episode(os.path.join(out, f"naive_{s}.mcap"), rollout_random(env, s, STEPS))
    dt = time.perf_counter() - t0
    env.close()
    return episodes * (STEPS + 1) / dt


def ours_fps(episodes: int, workers: int, out: str) -> float:
    t0 = time.perf_counter()
    collect(CollectConfig(out=out, episodes=episodes, seed=10_000, workers=workers), progress=False)
    return episodes * (STEPS + 1) / (time.perf_counter() - t0)


def raw_render_fps(frames: int = 300) -> float:
    env = LorelTabletopEnv()
    env.reset(seed=0)
    env.render_images()
    t0 = time.perf_counter()
    for _ in range(frames):
        env.render_images()
    dt = time.perf_counter() - t0
    env.close()
    return frames / dt


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--naive-episodes", type=int, default=4)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    args = ap.parse_args(argv)
    tmp = tempfile.mkdtemp(prefix="lorel_bench_")
    try:
        naive = naive_fps(args.naive_episodes, tmp)
        raw = raw_render_fps()
        ours = ours_fps(args.episodes, args.workers, os.path.join(tmp, "ours"))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    ceiling = raw * args.workers
    print(f"cores/workers            {os.cpu_count()}/{args.workers}")
    print(f"naive loop               {naive:8.1f} frames/s  (1 process, default render settings)")
    print(f"raw fast render          {raw:8.1f} frames/s  (1 process, render only)")
    print(f"ours, all workers        {ours:8.1f} frames/s")
    print(f"speed-up vs naive        {ours / naive:8.1f} x   (goal >= 10x)")
    print(f"fraction of raw x cores  {ours / ceiling:8.2f}     (goal >= 0.80)")


if __name__ == "__main__":
    main()
