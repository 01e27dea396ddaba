"""Where bf16 moves the dynamics model: its held-out PSNR by forward arithmetic, its gradients by training path.

A long bf16 dynamics run may end below an fp32 one of the same command (results/speed/README.md); this
asks where, without training. First the checkpoint's held-out test PSNR (the figure a run reports: the
first 64 test episodes, lorel.dynamics.train's validate) with the forward pass in fp32 and in bf16 autocast,
as a bf16 run measures it. Then, for K fixed training batches, the gradient
of the training loss (lorel.dynamics.train's step, before clipping) in a reference path (fp32, eager, torch's
own convolution backward) and in each path a run can train with, and prints per path:

- rel err: mean over batches of |g - g_ref| / |g_ref| (the whole model, then per top-level module);
- cos: mean cosine between g and g_ref;
- bias: |sum of (g - g_ref)| / sqrt(sum of |g - g_ref|^2) over the K batches: about 1 when the errors are
  independent from batch to batch, up to sqrt(K) when they point the same way (a systematic error, which
  steps do not average out);
- sys err: |mean of (g - g_ref)| / |mean g_ref|, the systematic error against the gradient steps follow;
- vs prev: rel err against the path in the row above (what one switch changes);
- and, as the yardstick, the batches' own spread: mean |g_ref,b - mean g_ref| / |mean g_ref|.

    python scripts/bf16_dynamics.py --run DYN_RUN --snapshot SNAP [--batches 16] [--out FILE.md]

bf16 without bf16 hardware is emulated (slower, and other kernels than AMX's): the output names the CPU.
"""

from __future__ import annotations

import argparse
import math
import platform
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from lorel.core.checkpoint import find_checkpoint, read_config, read_weights  # noqa: E402
from lorel.core.images import to_float_images  # noqa: E402
from lorel.core.loop import StepRNG, build_family  # noqa: E402
from lorel.core.precision import autocast, cpu_bf16_flags  # noqa: E402
from lorel.dynamics.model import DecoderCompiled  # noqa: E402
from lorel.dynamics.train import DynamicsFamily, TrainConfig  # noqa: E402

# (name, precision, fast convolution backward, decoder compiled); the first is the reference
PATHS = [("fp32, torch's conv backward, eager (reference)", "fp32", False, False),
         ("fp32, fast conv backward, eager", "fp32", True, False),
         ("fp32, fast conv backward, decoder compiled", "fp32", True, True),
         ("bf16, torch's conv backward, eager", "bf16", False, False),
         ("bf16, fast conv backward, eager", "bf16", True, False),
         ("bf16, fast conv backward, decoder compiled", "bf16", True, True)]


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def family(run: Path, snapshot: str, precision: str, fast: bool = True):
    """The run's family (its split and model settings) in ``precision``, holding the best/ weights."""
    cfg = TrainConfig(snapshot=snapshot, out="", precision=precision, fast_conv_backward=fast,
                      progress=False, **{k: v for k, v in read_config(run / "best").get("train", {}).items()
                                        if k in ("decode_steps", "batch_size", "preset", "model", "val_fraction",
                                                 "test_fraction", "split_seed", "val_episodes")})
    fam, ctx = build_family(cfg, DynamicsFamily)
    ckpt = find_checkpoint(run, "best")
    fam.model.load_state_dict(read_weights(ckpt, read_config(ckpt, "dynamics")))
    return fam, ctx


def heldout_psnr(run: Path, snapshot: str, precision: str) -> float:
    """The test PSNR a run reports, with the forward pass in ``precision`` (as lorel.core.loop validates)."""
    fam, ctx = family(run, snapshot, precision)
    with torch.no_grad(), autocast(ctx.device, precision):
        return fam.validate("test")["psnr"]


def gradients(run: Path, snapshot: str, precision: str, fast: bool, compiled: bool, batches: list) -> tuple:
    """Per batch: (loss, {parameter name: gradient in fp32}) of the checkpoint's weights in one path."""
    fam, ctx = family(run, snapshot, precision, fast)
    net = DecoderCompiled(fam.model) if compiled else fam.model
    names, params = zip(*[(n, p) for n, p in fam.model.named_parameters() if p.requires_grad])
    out = []
    for first, actions, targets, decode in batches:
        with ctx.autocast():
            loss = F.mse_loss(net(to_float_images(first), actions, decode).float(), to_float_images(targets))
        grads = torch.autograd.grad(loss, params)
        out.append((loss.item(), {n: g.detach().float().reshape(-1) for n, g in zip(names, grads)}))
    return out


def flat(g: dict, keys) -> torch.Tensor:
    return torch.cat([g[k] for k in keys]).double()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", type=Path, required=True, help="dynamics run folder (its best/ checkpoint)")
    ap.add_argument("--snapshot", required=True)
    ap.add_argument("--batches", type=int, default=16, help="0: the held-out PSNR only")
    ap.add_argument("--seed", type=int, default=1234, help="seed of the batches' draw")
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--out", type=Path, help="also write the table here (markdown)")
    args = ap.parse_args()
    if args.batches == 1 or args.batches < 0:
        raise SystemExit("--batches must be 0 or at least 2")
    if args.threads:
        torch.set_num_threads(args.threads)
    step = read_config(find_checkpoint(args.run, "best"))["step"]
    lines = [f"# Where bf16 moves the dynamics model: {args.run}/best (step {step})", "",
             f"CPU: {cpu_name()}; bf16 matrix flags: {', '.join(cpu_bf16_flags()) or 'none (bf16 emulated)'}; "
             f"oneDNN bf16: {torch.ops.mkldnn._is_mkldnn_bf16_supported()}; torch {torch.__version__}", "",
             "Held-out test PSNR (the figure a run reports) by the forward pass's arithmetic:", ""]
    psnr = {}
    for precision in ("fp32", "bf16"):
        t0 = time.perf_counter()
        psnr[precision] = heldout_psnr(args.run, args.snapshot, precision)
        lines.append(f"- {precision}: {psnr[precision]:.3f} dB ({time.perf_counter() - t0:.0f} s)")
        print(lines[-1], flush=True)
    lines += [f"- bf16 - fp32: {psnr['bf16'] - psnr['fp32']:+.3f} dB", ""]
    if args.batches:
        lines += gradient_table(args)
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        tmp = args.out.with_suffix(args.out.suffix + ".tmp")
        tmp.write_text(text)
        tmp.replace(args.out)


def gradient_table(args) -> list[str]:
    fam, _ = family(args.run, args.snapshot, "fp32")  # the run's batch size, decoded steps and split
    batches = [fam.fetch(i, StepRNG.of(args.seed + i)) for i in range(args.batches)]
    del fam
    results, seconds = {}, {}
    for name, precision, fast, compiled in PATHS:
        t0 = time.perf_counter()
        results[name] = gradients(args.run, args.snapshot, precision, fast, compiled, batches)
        seconds[name] = time.perf_counter() - t0
        print(f"{name}: {seconds[name]:.0f} s", flush=True)
    ref = results[PATHS[0][0]]
    keys = list(ref[0][1])
    groups = sorted({k.split(".")[0] for k in keys}, key=[k.split(".")[0] for k in keys].index)
    k = len(ref)
    ref_flat = [flat(g, keys) for _, g in ref]
    mean_ref = torch.stack(ref_flat).mean(0)
    spread = sum((r - mean_ref).norm().item() for r in ref_flat) / k / mean_ref.norm().item()
    lines = [f"Gradients of the training loss on {k} training batches (seed {args.seed}) by training path, "
             f"against {PATHS[0][0]}.", "",
             f"The batches' own spread (SGD noise), mean |g_b - mean g| / |mean g|: {spread:.3f}", "",
             "| path | loss - ref (mean) | rel err | cos | bias (1 = random, "
             f"{math.sqrt(k):.1f} = systematic) | sys err | vs prev | " + " | ".join(f"rel err {g}" for g in groups) + " | s |",
             "| --- " * (8 + len(groups)) + "|"]
    for (prev, *_), (name, *_) in zip(PATHS, PATHS[1:]):
        res = results[name]
        vs_prev = sum((flat(g, keys) - flat(p, keys)).norm().item() / flat(p, keys).norm().item()
                      for (_, g), (_, p) in zip(res, results[prev])) / k
        diffs = [flat(g, keys) - r for (_, g), r in zip(res, ref_flat)]
        rel = sum(d.norm().item() / r.norm().item() for d, r in zip(diffs, ref_flat)) / k
        cos = sum(F.cosine_similarity(d + r, r, dim=0).item() for d, r in zip(diffs, ref_flat)) / k
        total = torch.stack(diffs).sum(0)
        bias = total.norm().item() / math.sqrt(sum(d.norm().item() ** 2 for d in diffs))
        sys_err = total.norm().item() / k / mean_ref.norm().item()
        dloss = sum(lo - lr for (lo, _), (lr, _) in zip(res, ref)) / k
        per = []
        for grp in groups:
            gk = [x for x in keys if x.split(".")[0] == grp]
            per.append(sum((flat(g, gk) - flat(r, gk)).norm().item() / max(flat(r, gk).norm().item(), 1e-30)
                           for (_, g), (_, r) in zip(res, ref)) / k)
        lines.append(f"| {name} | {dloss:+.2e} | {rel:.3g} | {cos:.6f} | {bias:.2f} | {sys_err:.3g} | {vs_prev:.3g} | "
                     + " | ".join(f"{p:.3g}" for p in per) + f" | {seconds[name]:.0f} |")
    return lines


if __name__ == "__main__":
    main()
