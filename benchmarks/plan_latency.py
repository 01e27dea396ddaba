#!/usr/bin/env python
"""Latency of one CEM plan (200 candidates x 20 actions, 3 iterations) with the learned dynamics and the
LOReL reward (issue 10, planning half).

In one run, on the same models and the same CEM draws:
  fp32      lorel.plan.Planner with precision "fp32" (the arithmetic before the precision switch)
  fast      the default: precision "auto" (bf16 autocast where the CPU has bf16 matrix units), the candidates
            split over as many worker threads as torch has threads, one torch thread each
  one-batch the fast path with the candidates in one batch on torch's own threads (before the split)
  compiled  the fast path with the dynamics model and the reward through torch.compile (inductor, frozen
            weights; --no-compile skips it); its compile time is printed
  naive     one candidate at a time through the dynamics model and the reward, in the fast path's
            precision (context re-encoded per candidate, as a straightforward loop would); timed over
            --naive-candidates candidates and scaled to the plan's samples x iterations (CEM's own work is
            under 10% of a batched plan and far less of a naive one)
  service   (--service) POST /api/plan to a real uvicorn on loopback, on top of the fast path
p50 / p90 of fp32 and fast at 1 and 2 torch threads (alternating, so both see the same load), the share of a
plan in the dynamics rollout, the reward and CEM's own bookkeeping, the FLOPs of one plan
(torch.utils.flop_counter.FlopCounterMode) and the rate reached against this machine's own 2048 x 2048
matmul rate (fp32 and bf16) measured at the same thread count in the same run; each goal PASS / MISS.
"other" is what is neither rollout nor reward: CEM's sampling and elites, encoding the context frame, the
winner's frame. On a shared machine, compare figures within one run only (its 1-minute load is printed).

Without --dynamics / --reward the models are untrained, at the sizes the trainers make ("small" dynamics
preset, the paper's reward classifier): the arithmetic of a plan does not depend on the weights, so the
timing is that of trained models; the printed output says which were used.

    .venv/bin/python benchmarks/plan_latency.py
    .venv/bin/python benchmarks/plan_latency.py --dynamics RUN/dynamics --reward RUN/reward --service

--ranking REWARD runs a different check instead: does bf16 keep a trained reward's ranking of the candidates
CEM sees? From each task's start, --samples uniform candidates rolled through the true simulator are scored in
fp32 and bf16 (the same frames): largest and mean bf16 error, correlation, overlap of the 10% elites, and the
fp32 score of the candidate bf16 picks against the fp32 best.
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
GOAL_P50_S = 0.3  # one 200x20x3 plan with 2 threads
GOAL_OVER_NAIVE = 20.0  # batched vs one candidate at a time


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


def untrained_checkpoints(folder: Path) -> tuple[Path, Path]:
    """A dynamics checkpoint of the "small" preset and a reward checkpoint of the paper's size, untrained,
    written in the trainers' format so they load through the same code as trained ones."""
    from lorel.core.checkpoint import save_checkpoint
    from lorel.dynamics.model import DynamicsConfig, LatentRecurrentPredictor
    from lorel.dynamics.train import PRESETS
    from lorel.reward.model import RewardClassifier
    from lorel.text import TextEncoder

    torch.manual_seed(0)
    dcfg = DynamicsConfig(**PRESETS["small"])
    dyn = save_checkpoint(folder / "dynamics", LatentRecurrentPredictor(dcfg),
                          {"family": "dynamics", "step": 0, "model": dcfg.to_dict()})
    text = TextEncoder()
    rew = save_checkpoint(folder / "reward", RewardClassifier(text.dim),
                          {"family": "reward", "step": 0, "text_encoder": text.describe()})
    return dyn, rew


def naive_seconds_per_candidate(dyn, scorer, x0_img, emb, n: int, precision: str) -> float:
    """Score candidates one by one: encode, roll out, decode, score, per candidate."""
    from lorel.core.precision import autocast
    from lorel.plan import images_to_tensor

    x = images_to_tensor(x0_img, dyn.device)
    actions = torch.rand(n + 1, 20, 5, generator=torch.Generator().manual_seed(0)) * 2 - 1
    with torch.inference_mode(), autocast(dyn.device, precision):
        for i in range(n + 1):
            if i == 1:  # the first one warms up
                t = time.perf_counter()
            frame = dyn.model.predict_final(dyn.model.encode(x), actions[i:i + 1])
            scorer.logits(x, frame, emb)[0].float().sigmoid()
    return (time.perf_counter() - t) / n


def matmul_rate(dtype: torch.dtype, n: int = 2048, seconds: float = 1.0) -> float:
    """GFLOP/s of an n x n matmul at the current thread count (best of the calls in ``seconds``)."""
    a, b = torch.randn(n, n).to(dtype), torch.randn(n, n).to(dtype)
    a @ b
    best, t_end = float("inf"), time.perf_counter() + seconds
    while time.perf_counter() < t_end:
        t = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - t)
    return 2 * n ** 3 / best / 1e9


def plan_flops(planner, obs, cfg) -> float:
    """FLOPs of one plan (matmuls and convolutions, as torch's counter counts them). Counted in fp32: the
    counter's decompositions trip over autocast's mixed dtypes, and the count is the same in either; on the
    caller's thread (the counter is per thread) and with the encoder's plain modules."""
    from torch.utils.flop_counter import FlopCounterMode

    from lorel.core.nets import ConvEncoder

    ConvEncoder.fused_inference = False  # the counter does not see inside oneDNN's fused conv + ReLU
    try:
        with FlopCounterMode(display=False) as fc:
            planner.plan(obs, seed=0, config=cfg, with_frame=True)
    finally:
        ConvEncoder.fused_inference = True
    return float(fc.get_total_flops())


def ranking_parity(reward_path: str, samples: int, horizon: int) -> dict:
    from lorel.core.precision import autocast
    from lorel.envs import TASKS, LorelTabletopEnv
    from lorel.plan import Observation, SimulatorModel
    from lorel.plan.factory import build_cost, load_reward_for_planning

    reward = load_reward_for_planning(reward_path)
    sim, env = SimulatorModel(), LorelTabletopEnv()
    out = {}
    print(f"bf16 vs fp32 scores of {reward.version} on {samples} true-simulator candidates a task")
    print(f"  {'task':22}{'fp32 range':>14}{'err max':>9}{'err mean':>9}{'corr':>8}{'elites':>8}"
          f"{'bf16 pick':>10}{'best':>8}")
    try:
        for name, task in TASKS.items():
            obs, info = env.reset(seed=0, options={"layout": task.start(np.random.default_rng(0))})
            o = Observation(obs["image"], env.get_state(), info["state"])
            cost = build_cost("lorel", instruction=task.instruction, reward=reward)
            cand = torch.rand(samples, horizon, 5, generator=torch.Generator().manual_seed(0)) * 2 - 1
            frames = sim.bind(o)(cand)
            s = {}
            for p in ("fp32", "bf16"):
                with torch.inference_mode(), autocast("cpu", p):
                    s[p] = cost.bind(o)(frames).float()
            err = (s["bf16"] - s["fp32"]).abs()
            k = max(2, samples // 10)
            overlap = len(set(s["bf16"].topk(k).indices.tolist()) & set(s["fp32"].topk(k).indices.tolist()))
            r = {"fp32_min": float(s["fp32"].min()), "fp32_max": float(s["fp32"].max()),
                 "err_max": float(err.max()), "err_mean": float(err.mean()),
                 "corr": float(torch.corrcoef(torch.stack([s["bf16"], s["fp32"]]))[0, 1]),
                 "elite_overlap": overlap, "elites": k, "fp32_of_bf16_pick": float(s["fp32"][s["bf16"].argmax()])}
            out[name] = r
            print(f"  {name:22}{r['fp32_min']:7.3f}-{r['fp32_max']:.3f}{r['err_max']:9.4f}{r['err_mean']:9.4f}"
                  f"{r['corr']:8.4f}{overlap:5d}/{k:<2d}{r['fp32_of_bf16_pick']:10.4f}{r['fp32_max']:8.4f}")
    finally:
        sim.close()
        env.close()
    return out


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

    def __init__(self, dynamics, reward, threads: int):
        import httpx

        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        self.data = Path(tempfile.mkdtemp(prefix="plan-bench-"))
        self.headers = {"Authorization": f"Bearer {planner_token(self.data)}"}  # plan calls need a planner token
        env = dict(os.environ, LOREL_DATA_DIR=str(self.data), LOREL_PLAN_THREADS=str(threads),
                   LOREL_DYNAMICS_CHECKPOINT=str(Path(dynamics).resolve()),
                   LOREL_REWARD_CHECKPOINT=str(Path(reward).resolve()), OMP_NUM_THREADS=str(threads))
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


def verdict(ok: bool) -> str:
    return "PASS" if ok else "MISS"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dynamics", help="dynamics checkpoint (default: untrained, the small preset's size)")
    p.add_argument("--reward", help="reward checkpoint (default: untrained, the paper's size)")
    p.add_argument("--samples", type=int, default=200)
    p.add_argument("--horizon", type=int, default=20)
    p.add_argument("--iterations", type=int, default=3)
    p.add_argument("--repeats", type=int, default=10, help="timed plans per path and thread count")
    p.add_argument("--naive-candidates", type=int, default=60, help="candidates timed one at a time")
    p.add_argument("--no-compile", action="store_true", help="skip the torch.compile path")
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="torch thread counts to time")
    p.add_argument("--service", action="store_true", help="also time POST /api/plan on a real uvicorn")
    p.add_argument("--json", help="also write the figures here")
    p.add_argument("--ranking", metavar="REWARD", help="only the bf16 ranking check with this trained reward")
    args = p.parse_args(argv)
    if args.ranking:
        write_figures(args.json, {"ranking": ranking_parity(args.ranking, args.samples, args.horizon)})
        return 0

    from lorel.core.precision import cpu_bf16_flags, resolve_precision
    from lorel.plan import CEMConfig, LearnedDynamics, Observation, Planner
    from lorel.plan.factory import build_cost, load_reward_for_planning

    tmp = None
    if not (args.dynamics and args.reward):
        tmp = tempfile.TemporaryDirectory(prefix="plan-latency-")
        dyn_path, rew_path = untrained_checkpoints(Path(tmp.name))
        models = "untrained, at the trained models' sizes (timing only)"
    else:
        dyn_path, rew_path = Path(args.dynamics), Path(args.reward)
        models = "the given checkpoints"
    dyn = LearnedDynamics.from_checkpoint(args.dynamics or dyn_path)
    reward = load_reward_for_planning(args.reward or rew_path)  # as every planner gets it (channels-last on CPU)
    instruction = "open drawer"
    cost = build_cost("lorel", instruction=instruction, reward=reward)
    base = CEMConfig(samples=args.samples, horizon=args.horizon, iterations=args.iterations)
    fast_precision = resolve_precision(base.precision, "cpu")
    planner = Planner(dyn, cost, base)
    # the fast path as it ran before the candidates were split over worker threads: one batch on torch's threads
    one_batch = Planner(dyn, cost, base, candidate_threads=1)
    paths = {"fp32": (planner, base.with_options(precision="fp32")), "fast": (planner, base),
             "one-batch": (one_batch, base)}
    if not args.no_compile:
        creward = load_reward_for_planning(args.reward or rew_path, compile=True)
        paths["compiled"] = (Planner(LearnedDynamics.from_checkpoint(args.dynamics or dyn_path, compile=True),
                                     build_cost("lorel", instruction=instruction, reward=creward), base), base)
    img = start_view("open_drawer", 0)
    obs = Observation(img)

    res = {"plan": f"{args.samples} x {args.horizon} x {args.iterations}", "models": models,
           "dynamics": dyn.version, "reward": cost.version, "cpu_count": os.cpu_count(),
           "cpu_bf16": list(cpu_bf16_flags()), "fast_precision": fast_precision, "threads": {},
           # with 2 threads on a busy machine, OpenMP's spinning waits cost more than the plan (PASSIVE helps)
           "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "(default)")}
    flops = plan_flops(one_batch, obs, paths["fp32"][1])  # the counter is per thread: count on this one
    res["gflop_per_plan"] = flops / 1e9
    if "compiled" in paths:
        t = time.perf_counter()
        paths["compiled"][0].plan(obs, seed=0, config=base)
        res["compile_s"] = time.perf_counter() - t  # the first plan: compiling both models, then planning

    for threads in args.threads:
        torch.set_num_threads(threads)
        rates = {"fp32": matmul_rate(torch.float32), "bf16": matmul_rate(torch.bfloat16)}
        times = {k: [] for k in paths}
        parts = {k: np.zeros(3) for k in paths}
        for k, (pl, cfg) in paths.items():  # warm-up: allocator, oneDNN kernels
            pl.plan(obs, seed=0, config=cfg)
        for i in range(args.repeats):
            for k, (pl, cfg) in paths.items():  # alternating, so every path sees the same load
                t = time.perf_counter()
                r = pl.plan(obs, seed=i, config=cfg, with_frame=True)
                dt = time.perf_counter() - t
                times[k].append(dt)
                parts[k] += (r.timing["model_s"], r.timing["cost_s"], dt - r.timing["model_s"] - r.timing["cost_s"])
        row = {"matmul_gflops": rates, "load_average_1m": round(os.getloadavg()[0], 2)}
        for k in paths:
            p50 = pct(times[k], 50)
            share = parts[k] / np.sum(times[k])
            row[k] = {"n": len(times[k]), "p50_s": p50, "p90_s": pct(times[k], 90),
                      "dynamics_share": share[0], "reward_share": share[1], "cem_other_share": share[2],
                      "gflops": flops / p50 / 1e9}
            row[k]["fraction_of_bf16_matmul"] = row[k]["gflops"] / rates["bf16"]
        row["fast_over_fp32_p50"] = row["fp32"]["p50_s"] / row["fast"]["p50_s"]
        row["fast_over_one_batch_p50"] = row["one-batch"]["p50_s"] / row["fast"]["p50_s"]
        row["candidate_threads"] = planner.threads_for(args.samples)
        res["threads"][threads] = row

    goal_threads = 2 if 2 in args.threads else args.threads[-1]
    torch.set_num_threads(goal_threads)
    per = naive_seconds_per_candidate(dyn, reward.scorer, img, cost.text_emb, args.naive_candidates, fast_precision)
    res["naive"] = {"candidates_timed": args.naive_candidates, "threads": goal_threads, "per_candidate_s": per,
                    "plan_s": per * args.samples * args.iterations}
    g = res["threads"][goal_threads]
    best = min(("fast", "compiled") if "compiled" in paths else ("fast",), key=lambda k: g[k]["p50_s"])
    res["best_path"] = best
    res["naive_over_best_p50"] = res["naive"]["plan_s"] / g[best]["p50_s"]

    if args.service:
        from PIL import Image

        buf = io.BytesIO()
        Image.fromarray(img[0]).save(buf, format="PNG")
        body = {"instruction": instruction, "images": [base64.b64encode(buf.getvalue()).decode()],
                "options": {"samples": args.samples, "horizon": args.horizon, "iterations": args.iterations}}
        server = Service(dyn_path, rew_path, goal_threads)
        rtt, server_plan = [], []
        try:
            server.plan(body, 0)
            for i in range(args.repeats):
                a, b = server.plan(body, i)
                rtt.append(a)
                server_plan.append(b)
        finally:
            server.close()
        res["service"] = {"n": len(rtt), "p50_s": pct(rtt, 50), "p90_s": pct(rtt, 90),
                          "server_plan_p50_s": pct(server_plan, 50)}

    print(f"plan {res['plan']} (M x H x iterations); models: {models}; {os.cpu_count()} CPUs, bf16 units: "
          f"{', '.join(res['cpu_bf16']) or 'none'}; fast path precision: {fast_precision}; "
          f"OMP_WAIT_POLICY={res['omp_wait_policy']}")
    print(f"FLOPs of one plan (FlopCounterMode): {res['gflop_per_plan']:.1f} GFLOP")
    if "compile_s" in res:
        print(f"torch.compile: the first compiled plan took {res['compile_s']:.0f} s (compiling both models)")
    for threads, row in res["threads"].items():
        mm = row["matmul_gflops"]
        print(f"\n{threads} thread(s), 1-min load {row['load_average_1m']}; 2048^2 matmul: fp32 {mm['fp32']:.0f} "
              f"GFLOP/s, bf16 {mm['bf16']:.1f} GFLOP/s")
        # against the rate of the arithmetic the fast path runs: bf16 where the CPU has bf16 matrix units; without
        # them the fast path is fp32 and torch's bf16 matmul is emulated, a rate no plan is measured against
        ref = "bf16" if fast_precision == "bf16" else "fp32"
        print(f"  {'path':8}{'p50 s':>8}{'p90 s':>8}{'n':>4}{'GFLOP/s':>9}{'of ' + ref:>9}   dynamics / reward / other")
        for k in paths:
            r = row[k]
            print(f"  {k:8}{r['p50_s']:8.3f}{r['p90_s']:8.3f}{r['n']:4d}{r['gflops']:9.0f}"
                  f"{r['gflops'] / mm[ref]:9.0%}   {r['dynamics_share']:.0%} / {r['reward_share']:.0%} / "
                  f"{r['cem_other_share']:.0%}")
        print(f"  fast / fp32 (p50): {row['fast_over_fp32_p50']:.2f}x; fast / one-batch: "
              f"{row['fast_over_one_batch_p50']:.2f}x ({row['candidate_threads']} candidate thread(s) at "
              f"{threads} torch thread(s))")
    n = res["naive"]
    print(f"\nnaive (one candidate at a time, {fast_precision}, {goal_threads} threads): "
          f"{n['per_candidate_s'] * 1000:.1f} ms a candidate over {n['candidates_timed']}, "
          f"{n['plan_s']:.1f} s a plan")
    if "service" in res:
        s = res["service"]
        print(f"service (HTTP, {goal_threads} threads): p50 {s['p50_s']:.3f} s, p90 {s['p90_s']:.3f} s; server-side "
              f"plan p50 {s['server_plan_p50_s']:.3f} s")
    ratio = res["naive_over_best_p50"]
    res["goals"] = {}
    print(f"\ngoals ({goal_threads} threads):")
    for k in [k for k in ("fast", "compiled") if k in paths]:
        p50 = g[k]["p50_s"]
        res["goals"][f"{k}_p50_s"] = {"target": GOAL_P50_S, "value": p50, "pass": p50 <= GOAL_P50_S}
        print(f"  {verdict(p50 <= GOAL_P50_S)}  {k} plan p50 {p50:.3f} s (target <= {GOAL_P50_S} s)")
    res["goals"]["over_naive"] = {"target": GOAL_OVER_NAIVE, "value": ratio, "pass": ratio >= GOAL_OVER_NAIVE}
    print(f"  {verdict(ratio >= GOAL_OVER_NAIVE)}  {best} plan vs one candidate at a time {ratio:.1f}x "
          f"(target >= {GOAL_OVER_NAIVE:.0f}x)")
    write_figures(args.json, res)
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
