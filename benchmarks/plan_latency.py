#!/usr/bin/env python
"""Latency of one CEM plan (200 x 20 actions, 3 iterations) with the trained models.

Three ways, same models, same CEM sampling, measured in the same run:
  batched  every iteration's candidates go through the dynamics model and the
           reward as one tensor batch (lorel.plan.Planner)
  naive    one candidate at a time through the dynamics model and the reward
           (context re-encoded per candidate, as a straightforward loop would)
  service  POST /api/plan to a real uvicorn on loopback (PNG encode/decode,
           JSON, HTTP on top of the batched planner)

    .venv/bin/python benchmarks/plan_latency.py \
        --dynamics data/checkpoints/dynamics-small --reward data/checkpoints/reward-small
"""

from __future__ import annotations

import argparse
import base64
import io
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def pct(xs, q):
    return float(np.percentile(np.asarray(xs), q)) if len(xs) else float("nan")


def write_figures(path: str | None, res: dict) -> None:
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(res, indent=2))


def start_view(task_name: str, seed: int):
    from lorel.envs import TASKS, LorelTabletopEnv

    env = LorelTabletopEnv()
    obs, _ = env.reset(seed=seed, options={"layout": TASKS[task_name].start(np.random.default_rng(seed))})
    env.close()
    return obs["image"]


def naive_score_fn(dyn, scorer, x0_img, emb):
    """Score candidates one by one: encode, roll out, decode, score, per candidate."""
    from lorel.plan import images_to_tensor

    x = images_to_tensor(x0_img, dyn.device)

    def score(actions):
        out = torch.empty(actions.shape[0])
        with torch.no_grad():
            for i in range(actions.shape[0]):
                frame = dyn.model.predict_final(dyn.model.encode(x), actions[i:i + 1].to(dyn.device))
                out[i] = scorer.score(x, frame, emb)[0]
        return out

    return score


def planner_token(data: Path) -> str:
    sys.path.insert(0, str(ROOT))
    from app.db import Store, upgrade
    from app.settings import Settings
    from app.users import add_user

    settings = Settings(data_dir=data)
    upgrade(settings.database_url)
    store = Store(settings)
    try:
        with store.writing() as s:
            return add_user(s, "bench-robot", "planner")[1]
    finally:
        store.dispose()


def stop_server(proc: subprocess.Popen, log) -> None:
    proc.terminate()
    try:
        proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
    log.close()


class Service:
    """A real uvicorn on loopback serving the same checkpoints; `plan()` times one POST /api/plan."""

    def __init__(self, args):
        import httpx

        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        self.data = Path(tempfile.mkdtemp(prefix="plan-bench-"))
        self.headers = {"Authorization": f"Bearer {planner_token(self.data)}"}  # plan calls need a planner token
        env = dict(os.environ, LOREL_DATA_DIR=str(self.data), LOREL_PLAN_THREADS=str(args.threads),
                   LOREL_DYNAMICS_CHECKPOINT=str(Path(args.dynamics).resolve()),
                   LOREL_REWARD_CHECKPOINT=str(Path(args.reward).resolve()), OMP_NUM_THREADS=str(args.threads))
        self.log = open(self.data / "server.log", "w")
        self.proc = subprocess.Popen([sys.executable, "-m", "uvicorn", "app.main:create_app", "--factory", "--host",
                                      "127.0.0.1", "--port", str(port), "--log-level", "warning"],
                                     cwd=ROOT, env=env, stdout=self.log, stderr=subprocess.STDOUT)
        self.url = f"http://127.0.0.1:{port}/api/plan"
        self.client = httpx.Client(timeout=600)
        deadline = time.time() + 300
        while True:
            if self.proc.poll() is not None:
                raise SystemExit(f"uvicorn exited: {(self.data / 'server.log').read_text()[-2000:]}")
            try:
                if self.client.get(f"http://127.0.0.1:{port}/openapi.json", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.time() > deadline:
                raise SystemExit("uvicorn did not start in 300 s")
            time.sleep(0.5)

    def plan(self, body: dict, seed: int) -> tuple[float, float]:
        t = time.perf_counter()
        r = self.client.post(self.url, json={**body, "options": {**body["options"], "seed": seed}},
                             headers=self.headers)
        dt = time.perf_counter() - t
        if r.status_code != 200:
            raise SystemExit(f"service answered {r.status_code}: {r.text[:500]}")
        return dt, r.json()["timing"]["plan_s"]

    def close(self):
        self.client.close()
        stop_server(self.proc, self.log)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dynamics", default=str(ROOT / "data/checkpoints/dynamics-small"))
    p.add_argument("--reward", default=str(ROOT / "data/checkpoints/reward-small"))
    p.add_argument("--samples", type=int, default=200)
    p.add_argument("--horizon", type=int, default=20)
    p.add_argument("--iterations", type=int, default=3)
    p.add_argument("--repeats", type=int, default=10, help="timed batched plans (and service calls)")
    p.add_argument("--naive-repeats", type=int, default=2)
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads (the goal is stated for 2 cores)")
    p.add_argument("--no-service", action="store_true")
    p.add_argument("--json", help="also write the figures here")
    args = p.parse_args(argv)

    from lorel.plan import CEMConfig, LearnedDynamics, Observation, Planner, cem
    from lorel.plan.factory import build_cost, load_reward_for_planning

    torch.set_num_threads(args.threads)
    dyn = LearnedDynamics.from_checkpoint(args.dynamics)
    reward = load_reward_for_planning(args.reward)  # as every planner gets it (channels-last on CPU)
    scorer = reward.scorer
    instruction = "open drawer"
    cost = build_cost("lorel", instruction=instruction, reward=reward)
    cfg = CEMConfig(samples=args.samples, horizon=args.horizon, iterations=args.iterations)
    planner = Planner(dyn, cost, cfg)
    img = start_view("open_drawer", 0)
    obs = Observation(img)

    service = None
    if not args.no_service:
        from PIL import Image

        buf = io.BytesIO()
        Image.fromarray(img[0]).save(buf, format="PNG")
        body = {"instruction": instruction, "images": [base64.b64encode(buf.getvalue()).decode()],
                "options": {"samples": args.samples, "horizon": args.horizon, "iterations": args.iterations}}
        server = Service(args)
        service = {"round_trip": [], "server_plan": []}

    # Library and service calls alternate, so both see the same load from whatever else runs on the machine.
    planner.plan(obs, seed=0)  # warm-up (allocator, oneDNN kernels)
    if service is not None:
        server.plan(body, 0)
    batched, parts = [], []
    try:
        for i in range(args.repeats):
            t = time.perf_counter()
            r = planner.plan(obs, seed=i, with_frame=True)
            batched.append(time.perf_counter() - t)
            parts.append((r.timing["model_s"], r.timing["cost_s"]))
            if service is not None:
                rtt, plan_s = server.plan(body, i)
                service["round_trip"].append(rtt)
                service["server_plan"].append(plan_s)
    finally:
        if service is not None:
            server.close()

    emb = cost.text_emb
    naive = []
    for i in range(args.naive_repeats):
        t = time.perf_counter()
        cem(naive_score_fn(dyn, scorer, img, emb), cfg, torch.Generator().manual_seed(i))
        naive.append(time.perf_counter() - t)

    load = os.getloadavg()
    res = {
        "plan": f"{args.samples} x {args.horizon} x {args.iterations}", "threads": args.threads,
        "cpu_count": os.cpu_count(), "load_average_1m": round(load[0], 2),
        "dynamics": dyn.version, "reward": cost.version,
        "batched": {"n": len(batched), "p50_s": pct(batched, 50), "p95_s": pct(batched, 95),
                    "model_share": float(np.sum([m for m, _ in parts]) / np.sum(batched)),
                    "reward_share": float(np.sum([c for _, c in parts]) / np.sum(batched))},
        "naive": {"n": len(naive), "p50_s": pct(naive, 50), "p95_s": pct(naive, 95)},
    }
    res["naive_over_batched_p50"] = res["naive"]["p50_s"] / res["batched"]["p50_s"]
    if service:
        res["service"] = {"n": len(service["round_trip"]), "p50_s": pct(service["round_trip"], 50),
                          "p95_s": pct(service["round_trip"], 95),
                          "server_plan_p50_s": pct(service["server_plan"], 50)}
        res["service_overhead_p50_s"] = res["service"]["p50_s"] - res["service"]["server_plan_p50_s"]

    print(f"plan {res['plan']} (M x H x iterations), torch threads {args.threads}, "
          f"{os.cpu_count()} CPUs, 1-min load {res['load_average_1m']}")
    print(f"{'':22}{'p50 s':>9}{'p95 s':>9}{'n':>4}")
    print(f"{'batched (library)':22}{res['batched']['p50_s']:9.3f}{res['batched']['p95_s']:9.3f}{len(batched):4d}"
          f"   dynamics {res['batched']['model_share']:.0%}, reward {res['batched']['reward_share']:.0%}")
    print(f"{'naive (1 at a time)':22}{res['naive']['p50_s']:9.3f}{res['naive']['p95_s']:9.3f}{len(naive):4d}")
    if service:
        print(f"{'service (HTTP)':22}{res['service']['p50_s']:9.3f}{res['service']['p95_s']:9.3f}"
              f"{res['service']['n']:4d}   server-side plan p50 {res['service']['server_plan_p50_s']:.3f}")
    print(f"naive / batched (p50): {res['naive_over_batched_p50']:.1f}x")
    if service:
        print(f"service overhead over the plan itself (p50): {res['service_overhead_p50_s'] * 1000:.0f} ms")
    write_figures(args.json, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
