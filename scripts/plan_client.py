#!/usr/bin/env python
"""Closed-loop client: runs the simulator and asks the service for plans over HTTP.

    lorel serve ...   (with LOREL_DYNAMICS_CHECKPOINT and LOREL_REWARD_CHECKPOINT set)
    lorel users add robot-1 --role planner      (prints the token once)
    LOREL_TOKEN=... .venv/bin/python scripts/plan_client.py --url http://127.0.0.1:8000 --task open_drawer \
        --preset robot

Each episode starts from the task's start state. The client sends the current
camera image(s) and the episode's first image(s) as s0, executes the returned
actions (all of them for the sim preset, `replan_every` for the robot preset)
and checks the task's success after every step, as the evaluation protocol does.
"""

from __future__ import annotations

import argparse
import base64
import io
import json
import os
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import httpx  # noqa: E402
import numpy as np  # noqa: E402
from PIL import Image  # noqa: E402


def png_b64(img: np.ndarray) -> str:
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    return base64.b64encode(buf.getvalue()).decode()


def request_plan(client: httpx.Client, url: str, instruction: str, current, first, options: dict,
                 busy_retries: int = 30) -> dict:
    body = {"instruction": instruction, "images": [png_b64(v) for v in current],
            "initial_images": [png_b64(v) for v in first], "options": options}
    for _ in range(busy_retries + 1):
        r = client.post(f"{url.rstrip('/')}/api/plan", json=body)
        if r.status_code != 429:
            break
        time.sleep(float(r.headers.get("Retry-After", "1")))  # the planner's queue is full: wait as told
    if r.status_code != 200:
        try:
            detail = r.json().get("detail", r.text)
        except ValueError:
            detail = r.text
        raise SystemExit(f"plan_client: the service answered {r.status_code}: {detail}")
    return r.json()


def run_episode(client, url, env, task, seed: int, options: dict, episode_steps: int | None) -> dict:
    rng = np.random.default_rng(seed)
    obs, info = env.reset(seed=seed, options={"layout": task.start(rng)})
    q0 = info["state"].copy()
    first = obs["image"]
    step, plans, success_step = 0, [], None
    limit = episode_steps
    while success_step is None and (limit is None or step < limit):
        t = time.perf_counter()
        plan = request_plan(client, url, task.instruction, obs["image"], first,
                            {**options, "seed": seed * 1000 + len(plans)})
        rtt = time.perf_counter() - t
        cfg = plan["options"]
        if limit is None:
            limit = cfg["episode_steps"]
        execute = cfg["replan_every"] or cfg["horizon"]
        plans.append({"round_trip_s": round(rtt, 3), "server_s": plan["timing"]["total_s"],
                      "predicted_reward": round(plan["predicted_reward"], 4)})
        for a in plan["actions"][:execute]:
            obs, _, _, _, info = env.step(np.asarray(a, np.float32))
            step += 1
            if task.success(q0, info["state"]):
                success_step = step
                break
            if step >= limit:
                break
    return {"task": task.name, "seed": seed, "success": success_step is not None, "success_step": success_step,
            "steps": step, "plans": len(plans), "models": plan["models"], "plan_calls": plans}


def main(argv=None) -> int:
    from lorel.envs import TASKS, LorelTabletopEnv

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--url", default="http://127.0.0.1:8000")
    p.add_argument("--task", default="open_drawer", choices=sorted(TASKS))
    p.add_argument("--episodes", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--preset", choices=["sim", "robot"], default="sim")
    p.add_argument("--samples", type=int)
    p.add_argument("--iterations", type=int)
    p.add_argument("--episode-steps", type=int, help="default: the preset's (20 sim, 30 robot)")
    p.add_argument("--timeout", type=float, default=300.0, help="seconds per HTTP request")
    p.add_argument("--token", default=os.environ.get("LOREL_TOKEN", ""),
                   help="a planner token (`lorel users add NAME --role planner`); default: $LOREL_TOKEN")
    args = p.parse_args(argv)

    options = {"preset": args.preset}
    if args.samples:
        options["samples"] = args.samples
    if args.iterations:
        options["iterations"] = args.iterations
    env = LorelTabletopEnv(max_episode_steps=10**6)
    results = []
    try:
        headers = {"Authorization": f"Bearer {args.token}"} if args.token else {}
        with httpx.Client(timeout=args.timeout, headers=headers) as client:
            for k in range(args.episodes):
                res = run_episode(client, args.url, env, TASKS[args.task], args.seed + k, options, args.episode_steps)
                results.append(res)
                print(json.dumps(res), flush=True)
    except httpx.HTTPError as exc:
        print(f"plan_client: cannot reach {args.url}: {exc}", file=sys.stderr)
        return 1
    finally:
        env.close()
    rtts = [c["round_trip_s"] for r in results for c in r["plan_calls"]]
    print(json.dumps({"task": args.task, "episodes": len(results),
                      "successes": sum(r["success"] for r in results),
                      "median_round_trip_s": float(np.median(rtts)) if rtts else None}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
