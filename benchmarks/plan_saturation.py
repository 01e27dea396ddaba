#!/usr/bin/env python
"""Annotator latency while the planner is saturated (issue 12, item 1).

A real uvicorn on loopback serves both the annotator routes and POST /api/plan. Phases alternate:
  idle        annotators only: POST /api/tasks/next and GET the episode's frame sheet, in a loop
  saturated   the same annotators, plus --plan-clients clients sending the largest plans the
              settings allow, as fast as the service takes them (after a 429 a client waits
              Retry-After, at most 0.5 s, so the queue stays full)
and the script prints p50 / p95 / p99 per annotator call in each phase, the saturated / idle
ratios, the plans completed and refused (429), and the server's peak memory.

    .venv/bin/python benchmarks/plan_saturation.py --dynamics CK --reward RUN
    .venv/bin/python benchmarks/plan_saturation.py --tiny    (trains 12-step models first: plumbing only)
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import io
import os
import socket
import subprocess
import sys
import tempfile
import time
from collections import Counter, defaultdict
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from plan_latency import pct, stop_server, write_figures  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def collect_episodes(out: Path, n: int) -> Path:
    from lorel.data.collect import CollectConfig, collect

    collect(CollectConfig(out=str(out), episodes=n, seed=1000, workers=2), progress=False)
    return out


def train_tiny(episodes: Path, work: Path) -> tuple[Path, Path]:
    """The tests' tiny models: real checkpoints, a few steps each (latency, not quality)."""
    import torch

    from lorel.data.snapshot import snapshot_from_folder
    from lorel.dynamics.train import TrainConfig as DynConfig
    from lorel.dynamics.train import train as train_dynamics
    from lorel.reward.train import TrainConfig as RewardConfig
    from lorel.reward.train import train as train_reward

    torch.set_num_threads(1)
    snap, problems = snapshot_from_folder(episodes, work / "snapshot", progress=False)
    if problems:
        raise SystemExit(f"snapshot problems: {problems[:3]}")
    dyn, rew = work / "dynamics", work / "reward"
    train_dynamics(DynConfig(snapshot=str(snap), out=str(dyn), preset="tiny", steps=12, batch_size=4, decode_steps=2,
                             val_fraction=0.1, val_episodes=4, eval_every=12, log_every=6, ckpt_every=12, warmup=2,
                             device="cpu", threads=1, progress=False))
    train_reward(RewardConfig(snapshot=str(snap), out=str(rew), steps=4, n_pos=4, eval_every=2, eval_rows=16,
                              threads=1, device="cpu", progress=False, test_fraction=0.25))
    return dyn, rew


def prepare_store(data: Path, episodes: Path, annotators: int) -> tuple[list[str], str]:
    from app.db import Store, upgrade
    from app.ingest import ingest_folder
    from app.settings import Settings
    from app.users import add_user

    settings = Settings(data_dir=data)
    upgrade(settings.database_url)
    store = Store(settings)
    try:
        ingest_folder(store, episodes, dataset="bench", progress=False)
        with store.writing() as s:
            tokens = [add_user(s, f"annotator{i}")[1] for i in range(annotators)]
            robot = add_user(s, "robot", "planner")[1]
    finally:
        store.dispose()
    return tokens, robot


class Server:
    def __init__(self, data: Path, dynamics: Path, reward: Path, plan_threads: int):
        self.port = free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        env = dict(os.environ, LOREL_DATA_DIR=str(data), LOREL_DYNAMICS_CHECKPOINT=str(dynamics.resolve()),
                   LOREL_REWARD_CHECKPOINT=str(reward.resolve()), LOREL_PLAN_THREADS=str(plan_threads))
        self.log = open(data / "server.log", "w")
        self.proc = subprocess.Popen([sys.executable, "-m", "uvicorn", "app.main:create_app", "--factory", "--host",
                                      "127.0.0.1", "--port", str(self.port), "--log-level", "warning",
                                      "--timeout-keep-alive", "30"],  # as `lorel serve`: no idle-close races
                                     cwd=ROOT, env=env, stdout=self.log, stderr=subprocess.STDOUT)

    def wait(self, robot: str) -> dict:
        import httpx

        deadline = time.time() + 300
        while True:
            if self.proc.poll() is not None:
                raise SystemExit(f"uvicorn exited: {Path(self.log.name).read_text()[-2000:]}")
            try:
                r = httpx.get(f"{self.base}/api/plan/status", headers={"Authorization": f"Bearer {robot}"}, timeout=2)
                if r.status_code == 200 and r.json()["ready"]:
                    return r.json()
            except httpx.HTTPError:
                pass
            if time.time() > deadline:
                raise SystemExit("the service did not get ready in 300 s")
            time.sleep(0.5)

    def peak_rss_mb(self) -> float:
        for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
        return float("nan")

    def close(self):
        stop_server(self.proc, self.log)


async def annotator(client, token: str, stop: asyncio.Event, lat: dict, codes: Counter):
    import httpx

    h = {"Authorization": f"Bearer {token}"}
    while not stop.is_set():
        t0 = time.perf_counter()
        try:
            r = await client.post("/api/tasks/next", headers=h)
        except httpx.TransportError as exc:  # counted, so a dropped annotator call shows in the figures
            codes[("next", type(exc).__name__)] += 1
            continue
        lat["next"].append(time.perf_counter() - t0)
        codes[("next", r.status_code)] += 1
        task = r.json().get("task") if r.status_code == 200 else None
        if task is None:
            await asyncio.sleep(0.1)
            continue
        t0 = time.perf_counter()
        r = await client.get(task["episode"]["frames_url"], headers=h)
        lat["frames"].append(time.perf_counter() - t0)
        codes[("frames", r.status_code)] += 1


async def planner_client(client, robot: str, body: dict, stop: asyncio.Event, codes: Counter):
    import httpx

    h = {"Authorization": f"Bearer {robot}"}
    while not stop.is_set():
        try:
            r = await client.post("/api/plan", json=body, headers=h)
        except httpx.TransportError as exc:
            codes[type(exc).__name__] += 1
            continue
        codes[r.status_code] += 1
        if r.status_code == 429:
            await asyncio.sleep(min(0.5, float(r.headers.get("Retry-After", "1"))))
        elif r.status_code != 200:
            raise SystemExit(f"plan request answered {r.status_code}: {r.text[:300]}")


async def phase(base: str, tokens: list[str], robot: str, body: dict | None, clients: int, seconds: float):
    import httpx

    lat: dict[str, list[float]] = defaultdict(list)
    codes: Counter = Counter()
    plan_codes: Counter = Counter()
    stop = asyncio.Event()
    async with httpx.AsyncClient(base_url=base, timeout=60) as ann, \
            httpx.AsyncClient(base_url=base, timeout=600,
                              limits=httpx.Limits(max_connections=clients + 1)) as plans:
        jobs = [asyncio.create_task(annotator(ann, t, stop, lat, codes)) for t in tokens]
        if body is not None:
            jobs += [asyncio.create_task(planner_client(plans, robot, body, stop, plan_codes)) for _ in range(clients)]
        await asyncio.sleep(seconds)
        stop.set()
        await asyncio.gather(*jobs)
    return lat, codes, plan_codes


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dynamics")
    p.add_argument("--reward")
    p.add_argument("--tiny", action="store_true", help="train tiny models first (when no checkpoints are given)")
    p.add_argument("--episodes", type=int, default=48, help="episodes collected for the annotators (and --tiny)")
    p.add_argument("--annotators", type=int, default=4)
    p.add_argument("--plan-clients", type=int, default=12, help="more than the plan queue holds (default 4)")
    p.add_argument("--seconds", type=float, default=8.0, help="per phase")
    p.add_argument("--rounds", type=int, default=2, help="idle/saturated pairs, alternating")
    p.add_argument("--plan-threads", type=int, default=1, help="LOREL_PLAN_THREADS of the server")
    p.add_argument("--json", help="also write the figures here")
    args = p.parse_args(argv)
    if not (args.dynamics and args.reward) and not args.tiny:
        p.error("give --dynamics and --reward, or --tiny")

    from app.settings import Settings

    limits = Settings()
    work = Path(tempfile.mkdtemp(prefix="plan-saturation-"))
    print(f"collecting {args.episodes} episodes in {work}", flush=True)
    episodes = collect_episodes(work / "episodes", args.episodes)
    if args.dynamics and args.reward:
        dyn, rew = Path(args.dynamics), Path(args.reward)
    else:
        print("training tiny models", flush=True)
        dyn, rew = train_tiny(episodes, work)
    tokens, robot = prepare_store(work / "data", episodes, args.annotators)
    server = Server(work / "data", dyn, rew, args.plan_threads)
    try:
        status = server.wait(robot)
        from PIL import Image

        from lorel.envs import TASKS, LorelTabletopEnv

        env = LorelTabletopEnv()
        obs, _ = env.reset(seed=0, options={"layout": TASKS["open_drawer"].start(np.random.default_rng(0))})
        env.close()
        buf = io.BytesIO()
        Image.fromarray(obs["image"][0]).save(buf, format="PNG")
        body = {"instruction": "open drawer", "images": [base64.b64encode(buf.getvalue()).decode()],
                "options": {"samples": limits.plan_max_samples, "horizon": limits.plan_max_horizon,
                            "iterations": limits.plan_max_iterations}}
        results = {"idle": defaultdict(list), "saturated": defaultdict(list)}
        codes, plan_codes = Counter(), Counter()
        for _ in range(args.rounds):
            for name, b in (("idle", None), ("saturated", body)):
                lat, c, pc = asyncio.run(phase(server.base, tokens, robot, b, args.plan_clients, args.seconds))
                for k, v in lat.items():
                    results[name][k] += v
                codes.update(c)
                plan_codes.update(pc)
        import httpx

        final = httpx.get(f"{server.base}/api/plan/status", headers={"Authorization": f"Bearer {robot}"}).json()
        rss = server.peak_rss_mb()
    finally:
        server.close()

    load = os.getloadavg()
    res = {"annotators": args.annotators, "plan_clients": args.plan_clients, "seconds_per_phase": args.seconds,
           "rounds": args.rounds, "plan": body["options"], "plan_queue": status["capacity"],
           "cpu_count": os.cpu_count(), "load_average_1m": round(load[0], 2), "server_peak_rss_mb": round(rss, 1),
           "plans": {"completed": final["completed"], "refused_429": plan_codes.get(429, 0),
                     "cancelled": final["cancelled"], "median_plan_s": final["recent_plan_s"]},
           "errors": {f"{k[0]} {k[1]}": v for k, v in codes.items() if k[1] != 200},
           "plan_transport_errors": {k: v for k, v in plan_codes.items() if isinstance(k, str)}}
    print(f"\n{args.annotators} annotators; {args.plan_clients} plan clients sending "
          f"{body['options']['samples']} x {body['options']['horizon']} x {body['options']['iterations']} plans; "
          f"plan queue {status['capacity']}; {os.cpu_count()} CPUs, 1-min load {res['load_average_1m']}")
    print(f"{'':18}{'n':>7}{'p50 ms':>9}{'p95 ms':>9}{'p99 ms':>9}")
    for endpoint in ("next", "frames"):
        for name in ("idle", "saturated"):
            xs = results[name][endpoint]
            res[f"{endpoint}_{name}"] = {"n": len(xs), "p50_ms": 1000 * pct(xs, 50), "p95_ms": 1000 * pct(xs, 95),
                                         "p99_ms": 1000 * pct(xs, 99)}
            r = res[f"{endpoint}_{name}"]
            print(f"{endpoint + ' ' + name:18}{r['n']:7d}{r['p50_ms']:9.1f}{r['p95_ms']:9.1f}{r['p99_ms']:9.1f}")
        for q in ("p50_ms", "p99_ms"):
            ratio = res[f"{endpoint}_saturated"][q] / res[f"{endpoint}_idle"][q]
            res[f"{endpoint}_saturated_over_idle_{q[:3]}"] = ratio
        print(f"{endpoint}: saturated / idle  p50 {res[f'{endpoint}_saturated_over_idle_p50']:.2f}x, "
              f"p99 {res[f'{endpoint}_saturated_over_idle_p99']:.2f}x")
    print(f"plans completed {final['completed']} (median {final['recent_plan_s']} s), refused with 429: "
          f"{plan_codes.get(429, 0)}; annotator errors: {res['errors'] or 'none'}; "
          f"server peak RSS {res['server_peak_rss_mb']} MB")
    write_figures(args.json, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
