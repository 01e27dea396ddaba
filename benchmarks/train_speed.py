"""Training speed of every model family: the fp32 path the project had against the fast path, in one run.

For each family (reward, dynamics, LCBC, LCRL) and each path it steps the family as the training loop
does and prints samples/s, the GFLOP a sample (torch's FLOP counter, forward + backward), the GFLOP/s
reached, the fraction of this machine's fp32 and bf16 matmul rates measured in the same run (a
2048x2048 matmul at the same thread count), and where a step's time goes:

  fetch     sampling, the gather from the memory-mapped snapshot, the copy to the device
  prepare   uint8 -> float, augmentation (reward), the target network (LCRL), text lookups
  forward   the model's forward pass
  backward  the loss and the backward pass (and gradient clipping)
  optimiser the Adam step

Paths:
  fp32  what training did before issue 10: fp32 NCHW, kornia's ColorJitter + RandomAffine for the
        reward (the module this project used, kept below as the baseline), every frame of an episode
        gathered for a dynamics step, the batch fetched in the step itself, torch's multi-tensor Adam
        and oneDNN's own convolution backward (the dynamics model's blended output head is the
        current one on both paths, so its fp32 row is a little faster than before issue 10);
  fast  the default now: precision "auto" (bf16 autocast here if the CPU has AMX / AVX-512 BF16),
        channels-last, the batched augmentation, only the decoded frames gathered, the next batch
        fetched in a background thread while this step runs where torch's threads leave a core for it
        (lorel.core.loop.prefetch_pays, as the training loop decides), the convs'
        fast backward (lorel.core.nets: tiny outputs as matmuls, the transposed convs' bias gradient
        apart) and the fused Adam step;
  fast+compile  the same with torch.compile, as a run of >= COMPILE_MIN_STEPS steps gets it by
        default (``--compile``); its compile time is printed, its stages are not (hooks do not
        survive compilation), and it is only run where asked because compiling takes minutes here.

The two paths alternate in blocks so load from other processes hits both alike; figures on a shared
machine vary about 2x from run to run, so compare only within one run. ``--side-by-side`` also runs
two fast reward trainings at once, one thread each, as scripts/reproduce.sh does.

    python benchmarks/train_speed.py --snapshot SNAP [--steps 8] [--threads 1 2] [--families reward dynamics]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor

import torch
from torch.utils.flop_counter import FlopCounterMode

from lorel.core.dist import step_seed
from lorel.core.loop import StepRNG, build_family, prefetch_pays
from lorel.core.nets import set_fast_conv_backward
from lorel.core.precision import cpu_bf16_flags

GOAL_SPEEDUP = 3.0  # reward and dynamics samples/s against the fp32 path
GOAL_BF16_FRACTION = 0.30  # each training step's GFLOP/s against the bf16 matmul rate


# -- the baseline's augmentation: the kornia module the reward used before issue 10 --------------------------------
class KorniaPairAugment(torch.nn.Module):
    def __init__(self, jitter=0.02, translate=0.1, scale=(0.9, 1.1), degrees=0.0):
        super().__init__()
        import kornia.augmentation as K

        self.ops = torch.nn.ModuleList([K.ColorJitter(jitter, jitter, jitter, jitter, p=1.0),
                                        K.RandomAffine(degrees=degrees, translate=(translate, translate),
                                                       scale=tuple(scale), p=1.0, padding_mode="border")])

    @torch.no_grad()
    def forward(self, s0, s, generator=None):
        shape = s0.shape
        x0, x1 = s0.reshape(-1, *shape[2:]), s.reshape(-1, *shape[2:])
        for op in self.ops:
            params = op.forward_parameters(x0.shape)
            x0, x1 = op(x0, params=params), op(x1, params=params)
        return x0.reshape(shape).clamp_(0, 1), x1.reshape(shape).clamp_(0, 1)


def matmul_rate(dtype: torch.dtype, n: int = 2048, reps: int = 5) -> float:
    """GFLOP/s of an n x n matmul at the current thread count (best of reps)."""
    a, b = torch.randn(n, n).to(dtype), torch.randn(n, n).to(dtype)
    a @ b
    best = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - t0)
    return 2 * n ** 3 / best / 1e9


# -- families -------------------------------------------------------------------------------------------------
def make(family: str, snapshot: str, out: str, fast: bool, threads: int, cache_dir: str | None):
    common = dict(snapshot=snapshot, out=out, threads=threads, device="cpu", progress=False,
                  precision="auto" if fast else "fp32", channels_last=fast, fast_conv_backward=fast,
                  fused_optimizer=fast)
    if family == "reward":
        from lorel.reward.train import RewardFamily, TrainConfig

        fam, ctx = build_family(TrainConfig(**common, cache_dir=cache_dir), RewardFamily)
        if not fast:
            fam.augment = KorniaPairAugment()
    elif family == "dynamics":
        from lorel.dynamics.train import DynamicsFamily, TrainConfig

        fam, ctx = build_family(TrainConfig(**common), DynamicsFamily)
        if not fast:
            fam.fetch = _old_dynamics_fetch(fam)
    elif family in ("lcbc", "lcrl"):
        from lorel.baselines.lcbc import LCBC, LCBCConfig
        from lorel.baselines.lcrl import LCRL, LCRLConfig
        from lorel.baselines.loop import _family

        cfg_cls, algo = (LCBCConfig, LCBC) if family == "lcbc" else (LCRLConfig, LCRL)
        fam, ctx = build_family(cfg_cls(**common), _family(algo, None))
    else:
        raise SystemExit(f"unknown family {family!r}")
    return fam, ctx


def _old_dynamics_fetch(fam):
    """The dynamics batch as it was made before: every frame of each episode gathered, then the decoded ones."""

    def fetch(step, rng):
        cfg, g = fam.cfg, rng.torch
        rows = torch.randint(len(fam.data), (fam.local_batch,), generator=g)
        extra = torch.randperm(fam.steps_per_ep - 1, generator=g)[: cfg.decode_steps - 1] + 1
        decode = torch.cat([extra.sort().values, torch.tensor([fam.steps_per_ep])])
        fr = fam.data.frames[rows]  # (B, V, T+1, H, W, 3): every frame of each episode, as before
        first, targets = fr[:, :, 0], fr[:, :, 1:].transpose(1, 2)  # uint8: train_step converts on the device
        actions = fam.data.actions[rows]
        return first, actions, targets[:, decode - 1], decode
    return fetch


class StageClock:
    """Where one step's time goes, from hooks on the model and the optimiser (works for every family)."""

    def __init__(self, fam):
        self.fam, self.marks = fam, {}
        m, opt = fam.model, fam.opt
        self.handles = [m.register_forward_pre_hook(lambda *_: self._mark("fwd0", first=True)),
                        m.register_forward_hook(lambda *_: self._mark("fwd1")),
                        opt.register_step_pre_hook(lambda *_: self._mark("opt0")),
                        opt.register_step_post_hook(lambda *_: self._mark("opt1"))]

    def _mark(self, key, first=False):
        if first and key in self.marks:
            return  # LCRL calls its model more than once a step: forward runs from the first call
        self.marks[key] = time.perf_counter()

    def step(self, fam, k: int, prefetched=None) -> dict:
        """One training step; returns seconds per stage."""
        seed = step_seed(0, k)
        torch.manual_seed(seed)
        rng = StepRNG.of(seed)
        self.marks = {}
        t0 = time.perf_counter()
        fetch = getattr(fam, "fetch", None)
        if prefetched is not None:
            batch = prefetched.result()
        elif fetch is not None:
            batch = fetch(k, rng)
        t1 = time.perf_counter()
        if fetch is not None:
            fam.train_step(fam.model, k, rng, batch)
        else:
            fam.train_step(fam.model, k, rng)
        t2 = time.perf_counter()
        m = self.marks
        return {"fetch": t1 - t0, "prepare": m["fwd0"] - t1, "forward": m["fwd1"] - m["fwd0"],
                "backward": m["opt0"] - m["fwd1"], "optimiser": m["opt1"] - m["opt0"], "total": t2 - t0}


def step_flops(fam) -> float:
    """FLOPs of one training step (forward + backward) by torch's counter."""
    seed = step_seed(0, 10 ** 6)
    rng = StepRNG.of(seed)
    counter = FlopCounterMode(display=False)
    # counted with the plain conv backward: the counter cannot see inside the matmul backward's custom op,
    # and both paths do the same arithmetic
    set_fast_conv_backward(fam.model, False)
    try:
        with counter:
            if getattr(fam, "fetch", None) is not None:
                fam.train_step(fam.model, 0, rng, fam.fetch(0, rng))
            else:
                fam.train_step(fam.model, 0, rng)
    finally:
        set_fast_conv_backward(fam.model, fam.cfg.fast_conv_backward)
    return float(counter.get_total_flops())


def run_block(fam, clock: StageClock, start: int, steps: int, prefetch: bool) -> list[dict]:
    rows = []
    fetch = getattr(fam, "fetch", None)
    pool = ThreadPoolExecutor(1) if prefetch and fetch is not None else None

    def submit(k):
        return pool.submit(fetch, k, StepRNG.of(step_seed(0, k)))

    nxt = submit(start) if pool else None
    for k in range(start, start + steps):
        cur = nxt
        if pool and k + 1 < start + steps:
            nxt = submit(k + 1)
        rows.append(clock.step(fam, k, cur))
    if pool:
        pool.shutdown()
    return rows


def compiled_rate(name, args, threads, tmp) -> dict:
    """Samples/s of the fast path under torch.compile, and what compiling cost (the first two steps' excess)."""
    fam, _ = make(name, args.snapshot, f"{tmp}/{name}-compiled", True, threads, f"{tmp}/text")
    net = getattr(fam, "compile_model", torch.compile)(fam.model)  # what the training loop compiles

    def step(k):
        s = step_seed(0, k)
        torch.manual_seed(s)
        rng = StepRNG.of(s)
        if getattr(fam, "fetch", None) is not None:
            fam.train_step(net, k, rng, fam.fetch(k, rng))
        else:
            fam.train_step(net, k, rng)

    t0 = time.perf_counter()
    step(0), step(1)
    first = time.perf_counter() - t0
    times = []
    for k in range(2, 2 + args.steps * args.rounds):
        t0 = time.perf_counter()
        step(k)
        times.append(time.perf_counter() - t0)
    per = statistics.median(times)
    return {"samples_per_s": fam.examples_per_step / per, "compile_s": first - 2 * per, "step_ms": per * 1e3}


def bench_family(name, args, threads, rates, tmp) -> dict:
    torch.set_num_threads(threads)
    built = {p: make(name, args.snapshot, f"{tmp}/{name}-{p}", p == "fast", threads, f"{tmp}/text") for p in
             ("fp32", "fast")}
    flops = {p: step_flops(built[p][0]) for p in built}
    clocks = {p: StageClock(built[p][0]) for p in built}
    for p, (fam, _) in built.items():  # warm-up
        run_block(fam, clocks[p], 0, 2, False)
    rows = {p: [] for p in built}
    k = 2
    for _ in range(args.rounds):
        for p, (fam, ctx) in built.items():  # the fast path prefetches where the training loop would
            rows[p] += run_block(fam, clocks[p], k, args.steps, prefetch=p == "fast" and prefetch_pays(ctx.device))
        k += args.steps
    out = {"family": name, "threads": threads}
    for p, (fam, ctx) in built.items():
        med = {s: statistics.median(r[s] for r in rows[p]) for s in rows[p][0]}
        n = fam.examples_per_step
        gflops = flops[p] / med["total"] / 1e9
        out[p] = {"precision": ctx.precision, "batch": n, "samples_per_s": n / med["total"],
                  "gflop_per_sample": flops[p] / n / 1e9, "gflop_per_s": gflops,
                  "of_fp32_matmul": gflops / rates["fp32"], "of_bf16_matmul": gflops / rates["bf16"],
                  "stages_ms": {s: round(v * 1e3, 1) for s, v in med.items()}}
    for h in clocks.values():
        for x in h.handles:
            x.remove()
    if args.compile and getattr(built["fast"][0], "compile_pays", False):  # what --compile auto would compile
        c = compiled_rate(name, args, threads, tmp)
        gflops = flops["fast"] / (c["step_ms"] / 1e3) / 1e9
        out["compiled"] = {**c, "gflop_per_s": gflops, "of_bf16_matmul": gflops / rates["bf16"]}
    best = out.get("compiled", out["fast"])
    out["speedup"] = best["samples_per_s"] / out["fp32"]["samples_per_s"]
    out["best_of_bf16_matmul"] = best["of_bf16_matmul"]
    return out


def print_rates(threads: int, rates: dict) -> None:
    print(f"\n== {threads} thread(s): 2048x2048 matmul fp32 {rates['fp32']:.0f} GFLOP/s, "
          f"bf16 {rates['bf16']:.1f} GFLOP/s")


def _pct(x: float, applies: bool = True) -> str:
    return f"{100 * x:7.0f}%" if applies else f"{'n/a':>8s}"


def print_family(r: dict, rates: dict) -> None:
    print(f"\n{r['family']} at {r['threads']} thread(s), batch {r['fast']['batch']}")
    print(f"  {'path':5s} {'prec':5s} {'samples/s':>10s} {'GFLOP/smp':>10s} {'GFLOP/s':>8s} {'%fp32mm':>8s} "
          f"{'%bf16mm':>8s}   stages ms (fetch / prepare / forward / backward / optimiser / total)")
    # The bf16 goal is for a machine whose fast path runs bf16; without bf16 matrix hardware auto means fp32 and
    # torch's bf16 matmul is emulated (well under 1 GFLOP/s on an AMD Zen 3), a rate no step is measured against.
    applies = r["fast"]["precision"] == "bf16"
    for p in ("fp32", "fast"):
        x = r[p]
        st = x["stages_ms"]
        print(f"  {p:5s} {x['precision']:5s} {x['samples_per_s']:10.1f} {x['gflop_per_sample']:10.3f} "
              f"{x['gflop_per_s']:8.1f} {_pct(x['of_fp32_matmul'])} {_pct(x['of_bf16_matmul'], applies)}   "
              + " / ".join(f"{st[s]:.0f}" for s in ("fetch", "prepare", "forward", "backward", "optimiser", "total")))
    if "compiled" in r:
        c = r["compiled"]
        print(f"  fast+compile   {c['samples_per_s']:10.1f} {'':10s} {c['gflop_per_s']:8.1f} {'':8s} "
              f"{_pct(c['of_bf16_matmul'], applies)}   step {c['step_ms']:.0f} ms; "
              f"compiling cost {c['compile_s']:.0f} s")
    print(f"  speed-up {r['speedup']:.2f}x ({'fast+compile' if 'compiled' in r else 'fast'} over fp32)", end="")
    if r["family"] in ("reward", "dynamics"):
        print(f"   goal >= {GOAL_SPEEDUP:.0f}x: {'PASS' if r['speedup'] >= GOAL_SPEEDUP else 'MISS'}", end="")
    if not applies:
        of_fp32 = r.get("compiled", r["fast"])["gflop_per_s"] / rates["fp32"]
        print(f"   step at {100 * of_fp32:.0f}% of the fp32 matmul rate; bf16 goal: n/a (the fast "
              "path runs fp32 here: no bf16 matrix hardware)")
        return
    frac = r["best_of_bf16_matmul"]
    print(f"   step at {100 * frac:.0f}% of the bf16 matmul rate, goal >= {100 * GOAL_BF16_FRACTION:.0f}%: "
          f"{'PASS' if frac >= GOAL_BF16_FRACTION else 'MISS'}")


def side_by_side(args) -> None:
    """Two fast reward benchmarks at once, one thread each (as reproduce.sh trains two models at a time)."""
    cmd = [sys.executable, __file__, "--snapshot", args.snapshot, "--threads", "1", "--families", "reward",
           "--steps", str(args.steps), "--rounds", "1", "--json-only"]
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True) for _ in range(2)]
    outs = [json.loads(p.communicate()[0].strip().splitlines()[-1]) for p in procs]
    fast = [o["results"][0]["fast"]["samples_per_s"] for o in outs]
    slow = [o["results"][0]["fp32"]["samples_per_s"] for o in outs]
    print(f"\nside by side, reward, two processes at 1 thread each: fast {fast[0]:.1f} + {fast[1]:.1f} = "
          f"{sum(fast):.1f} samples/s; fp32 {slow[0]:.1f} + {slow[1]:.1f} = {sum(slow):.1f} samples/s "
          f"({sum(fast) / sum(slow):.2f}x)")


def reprint(path: str) -> None:
    """The tables of a saved run, its derived figures computed from its own matmul rates."""
    try:
        doc = json.loads(open(path).read())
        results, machine = doc["results"], doc["machine"]
    except (OSError, ValueError, KeyError) as e:
        sys.exit(f"{path}: not a train_speed.py --json file ({e})")
    print(f"(reprinted from {path}; measured with torch {machine.get('torch')}, "
          f"bf16 flags {machine.get('cpu_bf16') or 'none'})")
    shown = None
    for r in results:
        rates = machine[f"matmul_gflops_{r['threads']}t"]
        if r["threads"] != shown:
            shown = r["threads"]
            print_rates(shown, rates)
        print_family(r, rates)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--snapshot", help="the snapshot to train from (required unless --reprint)")
    ap.add_argument("--steps", type=int, default=6, help="timed steps per path per round")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--families", nargs="+", default=["reward", "dynamics", "lcbc", "lcrl"])
    ap.add_argument("--side-by-side", action="store_true")
    ap.add_argument("--compile", action="store_true",
                    help="also time the fast path under torch.compile, for the families that compile by default")
    ap.add_argument("--json", help="also write the figures here")
    ap.add_argument("--json-only", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--reprint", metavar="JSON", help="print the tables of a run saved with --json, measuring nothing")
    args = ap.parse_args()
    if args.reprint:
        reprint(args.reprint)
        return
    if not args.snapshot:
        ap.error("--snapshot is required (or --reprint a saved run)")
    results, machine = [], {"cpu_bf16": list(cpu_bf16_flags()), "torch": torch.__version__}
    with tempfile.TemporaryDirectory() as tmp:
        for threads in args.threads:
            torch.set_num_threads(threads)
            rates = {"fp32": matmul_rate(torch.float32), "bf16": matmul_rate(torch.bfloat16)}
            machine[f"matmul_gflops_{threads}t"] = {k: round(v, 1) for k, v in rates.items()}
            if not args.json_only:
                print_rates(threads, rates)
            for name in args.families:
                with contextlib.redirect_stdout(sys.stderr) if args.json_only else contextlib.nullcontext():
                    r = bench_family(name, args, threads, rates, tmp)
                results.append(r)
                if not args.json_only:
                    print_family(r, rates)
    doc = {"machine": machine, "results": results, "steps": args.steps, "rounds": args.rounds}
    if args.json_only:
        print(json.dumps(doc))
        return
    if args.side_by_side:
        side_by_side(args)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(doc, f, indent=2)


if __name__ == "__main__":
    main()
