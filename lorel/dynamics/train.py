"""Train the video predictor on every episode of a snapshot (no language).

Reads top to bottom: settings, data, model, loop, checkpoint. Every random
choice of step k is drawn from a generator seeded by (seed, k, rank), so a run
resumed from a checkpoint takes exactly the batches the uninterrupted run would
have taken. Under `torchrun` each process takes its share of the batch and
DistributedDataParallel averages gradients; rank 0 evaluates, logs and saves.
"""

from __future__ import annotations

import csv
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from tqdm import tqdm

from ..data.snapshot import Snapshot
from .checkpoint import load_train_state, read_config, save_checkpoint, load_dynamics
from .data import EpisodeTensors, indices_digest, split_indices, to_float_frames
from .metrics import evaluate_horizons
from .model import DynamicsConfig, LatentRecurrentPredictor

PRESETS = {
    # what the project trains on CPU
    "small": {},
    # for tests: seconds per hundred steps
    "tiny": {"enc_channels": [8, 16, 16, 32], "dec_channels": [32, 16, 8, 8], "hidden": 64, "action_embed": 16},
}

LOG_FIELDS = ["step", "examples", "elapsed_s", "train_mse", "val_mse", "val_psnr", "copy_psnr", "lr"]


@dataclass
class TrainConfig:
    snapshot: str
    out: str
    preset: str = "small"
    model: dict = field(default_factory=dict)  # overrides of the preset's DynamicsConfig
    steps: int = 3000
    batch_size: int = 32  # global, split across processes
    lr: float = 1e-3
    lr_final: float = 1e-4  # cosine decay to this
    warmup: int = 100
    grad_clip: float = 1.0
    decode_steps: int = 6  # frames decoded (and scored) per sequence per step; the last step always
    val_fraction: float = 0.1
    split_seed: int = 0
    seed: int = 0
    val_episodes: int = 64  # held-out episodes scored at each evaluation
    eval_every: int = 200
    log_every: int = 25
    ckpt_every: int = 200
    max_minutes: float = 0.0  # stop (and save) after this wall time; 0 = no limit
    stop_after: int = 0  # stop (and save) after this many steps in this invocation; 0 = run to `steps`
    device: str = "auto"
    threads: int = 0  # torch CPU threads; 0 = leave as is
    progress: bool = True

    def model_config(self, views: int, image_size: int, action_dim: int) -> DynamicsConfig:
        if self.preset not in PRESETS:
            raise ValueError(f"unknown preset {self.preset!r}; choose from {sorted(PRESETS)}")
        return DynamicsConfig.from_dict({**PRESETS[self.preset], **self.model, "views": views,
                                         "image_size": image_size, "action_dim": action_dim})


def _dist_info() -> tuple[int, int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    return world, int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))


def pick_device(name: str, local_rank: int = 0) -> torch.device:
    if name == "auto":
        return torch.device(f"cuda:{local_rank}") if torch.cuda.is_available() else torch.device("cpu")
    return torch.device(name)


def lr_at(cfg: TrainConfig, step: int) -> float:
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    frac = min(1.0, (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup))
    return cfg.lr_final + 0.5 * (cfg.lr - cfg.lr_final) * (1 + math.cos(math.pi * frac))


def _step_generator(seed: int, step: int, rank: int) -> torch.Generator:
    return torch.Generator().manual_seed((seed * 1_000_003 + step) * 1_009 + rank)


def _append_log(path: Path, row: dict) -> None:
    new = not path.exists()
    with open(path, "a", newline="") as f:
        w = csv.DictWriter(f, LOG_FIELDS)
        if new:
            w.writeheader()
        w.writerow({k: row.get(k, "") for k in LOG_FIELDS})


def _truncate_log(path: Path, step: int) -> None:
    """On resume drop rows logged after the checkpoint, so the log matches an uninterrupted run."""
    if not path.exists():
        return
    with open(path, newline="") as f:
        rows = [r for r in csv.DictReader(f) if int(r["step"]) <= step]
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, LOG_FIELDS)
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, path)


def plot_curve(log_csv: Path, out_png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(log_csv, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.6))
    tr = [(int(r["step"]), float(r["train_mse"])) for r in rows if r["train_mse"]]
    if tr:
        a1.plot(*zip(*tr), label="train MSE (decoded steps)")
    va = [(int(r["step"]), float(r["val_mse"])) for r in rows if r["val_mse"]]
    if va:
        a1.plot(*zip(*va), "o-", label="held-out MSE (all steps)")
    a1.set_yscale("log")
    a1.set_xlabel("step")
    a1.legend()
    ps = [(int(r["step"]), float(r["val_psnr"]), float(r["copy_psnr"])) for r in rows if r["val_psnr"]]
    if ps:
        s, p, c = zip(*ps)
        a2.plot(s, p, "o-", label="model")
        a2.plot(s, c, "--", label="copy first frame")
    a2.set_xlabel("step")
    a2.set_ylabel("held-out PSNR, mean over 20 steps (dB)")
    a2.legend()
    fig.tight_layout()
    tmp = out_png.with_name(f".{out_png.name}.tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    os.replace(tmp, out_png)


def train(cfg: TrainConfig, resume: bool = False) -> dict:
    world, rank, local_rank = _dist_info()
    distributed = world > 1
    device = pick_device(cfg.device, local_rank)
    if device.type == "cuda":
        torch.cuda.set_device(device)
    if distributed and not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    if cfg.batch_size % world:
        raise ValueError(f"batch_size {cfg.batch_size} is not divisible by {world} processes")
    out = Path(cfg.out)
    main = rank == 0

    snap = Snapshot(cfg.snapshot)
    n, views, nframes, h, w, _ = snap.frames.shape
    if h != w:
        raise ValueError(f"{snap.path}: frames are {h}x{w}; the dynamics model needs square frames")
    steps_per_ep = nframes - 1
    if not 1 <= cfg.decode_steps <= steps_per_ep:
        raise ValueError(f"decode_steps must be in 1..{steps_per_ep}")
    train_idx, val_idx = split_indices(n, cfg.val_fraction, cfg.split_seed)
    if len(train_idx) == 0:
        raise ValueError(f"{snap.path}: no training episodes after a {cfg.val_fraction} hold-out")
    data = EpisodeTensors(snap, train_idx)
    val = EpisodeTensors(snap, val_idx[: cfg.val_episodes]) if len(val_idx) else None
    mcfg = cfg.model_config(views, h, snap.actions.shape[2])

    torch.manual_seed(cfg.seed)
    model = LatentRecurrentPredictor(mcfg).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    start = 0
    elapsed0 = 0.0
    has_ckpt = (out / "config.json").exists()
    if has_ckpt and not resume:
        raise ValueError(f"{out}: a checkpoint exists; pass --resume to continue it or choose another --out")
    if has_ckpt:
        prev = read_config(out)
        if prev.get("snapshot_hash") != snap.content_hash:
            raise ValueError(f"{out}: checkpoint was trained on snapshot {prev.get('snapshot_hash', '')[:12]}, "
                             f"not {snap.content_hash[:12]} ({snap.path})")
        if prev["model"] != mcfg.to_dict():
            raise ValueError(f"{out}: checkpoint model settings differ from the requested ones")
        state = load_train_state(out)
        if state is None:
            raise ValueError(f"{out}: no train_state.pt, cannot resume exactly")
        loaded = load_dynamics(out, device)
        model.load_state_dict(loaded.model.state_dict())
        opt.load_state_dict(state["optimizer"])
        start = int(state["step"])
        elapsed0 = float(state.get("elapsed_s", 0.0))
        if main:
            _truncate_log(out / "log.csv", start)
    net = torch.nn.parallel.DistributedDataParallel(model) if distributed else model
    local_batch = cfg.batch_size // world

    meta = {
        "snapshot": str(snap.path), "snapshot_hash": snap.content_hash, "episodes": int(n),
        "split": {"val_fraction": cfg.val_fraction, "split_seed": cfg.split_seed, "train": len(train_idx),
                  "val": len(val_idx), "val_digest": indices_digest(val_idx)},
        "train": {k: v for k, v in asdict(cfg).items()
                  if k not in ("snapshot", "out", "progress", "max_minutes", "stop_after", "threads")},
        "world_size": world, "device": device.type, "cameras": snap.cameras,
    }

    def checkpoint(step: int, elapsed: float, metrics: dict | None):
        if not main:
            return
        save_checkpoint(out, model, {**meta, "step": step, "elapsed_s": round(elapsed, 1),
                                     "val": metrics}, {"optimizer": opt.state_dict(), "elapsed_s": elapsed})
        plot_curve(out / "log.csv", out / "curve.png")

    def validate() -> dict | None:
        if val is None:
            return None
        m = evaluate_horizons(model, val, batch_size=32, device=device, with_ssim=False)
        model.train()
        return m

    if main:
        out.mkdir(parents=True, exist_ok=True)
    t0 = time.time() - elapsed0
    last_metrics = None
    running = []
    bar = tqdm(total=cfg.steps, initial=start, desc="dynamics", unit="step", disable=not (cfg.progress and main))
    model.train()
    step = start
    stopped_early = False
    while step < cfg.steps:
        g = _step_generator(cfg.seed, step, rank)
        rows = torch.randint(len(data), (local_batch,), generator=g)
        extra = torch.randperm(steps_per_ep - 1, generator=g)[: cfg.decode_steps - 1] + 1
        decode = torch.cat([extra.sort().values, torch.tensor([steps_per_ep])])
        ctx, actions, targets = data.batch(rows, device)
        tgt = to_float_frames(targets[:, decode - 1])
        for grp in opt.param_groups:
            grp["lr"] = lr_at(cfg, step)
        pred = net(ctx, actions, decode.to(device))
        loss = (pred - tgt).pow(2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        opt.step()
        step += 1
        running.append(loss.item())
        bar.update(1)
        timeout = (cfg.max_minutes > 0 and (time.time() - t0) > cfg.max_minutes * 60) or \
            (cfg.stop_after > 0 and step - start >= cfg.stop_after)
        if distributed:  # every process must agree to stop at the same step
            flag = torch.tensor([1.0 if timeout else 0.0], device=device)
            dist.all_reduce(flag)
            timeout = bool(flag.item() > 0)
        done = step >= cfg.steps or timeout
        if main and (step % cfg.log_every == 0 or done):
            row = {"step": step, "examples": step * cfg.batch_size, "elapsed_s": round(time.time() - t0, 1),
                   "train_mse": f"{np.mean(running):.6f}", "lr": f"{lr_at(cfg, step - 1):.2e}"}
            running = []
            if step % cfg.eval_every == 0 or done:
                last_metrics = validate()
                if last_metrics:
                    row.update(val_mse=f"{np.mean(last_metrics['mse']):.6f}",
                               val_psnr=f"{np.mean(last_metrics['psnr']):.3f}",
                               copy_psnr=f"{np.mean(last_metrics['copy_psnr']):.3f}")
                    bar.set_postfix(psnr=f"{np.mean(last_metrics['psnr']):.2f}",
                                    copy=f"{np.mean(last_metrics['copy_psnr']):.2f}")
            _append_log(out / "log.csv", row)
        if step % cfg.ckpt_every == 0 or done:
            checkpoint(step, time.time() - t0, _brief(last_metrics))
            if distributed:
                dist.barrier()
        if timeout and step < cfg.steps:
            stopped_early = True
            break
    bar.close()
    result = {"out": str(out), "step": step, "steps": cfg.steps, "stopped_early": stopped_early,
              "elapsed_s": round(time.time() - t0, 1), "world_size": world, "device": device.type,
              "val": _brief(last_metrics)}
    if distributed:
        result["replicas_in_sync"] = _replicas_in_sync(model)
        dist.barrier()
        dist.destroy_process_group()
    return result


def _replicas_in_sync(model: torch.nn.Module) -> bool:
    """Every process holds the same weights after training (what DDP promises; checked, not assumed)."""
    flat = torch.cat([p.detach().flatten().double() for p in model.parameters()])
    sig = torch.stack([flat.sum(), flat.abs().sum(), (flat * torch.arange(len(flat), dtype=torch.float64,
                                                                           device=flat.device)).sum()])
    lo, hi = sig.clone(), sig.clone()
    dist.all_reduce(lo, op=dist.ReduceOp.MIN)
    dist.all_reduce(hi, op=dist.ReduceOp.MAX)
    return bool(torch.equal(lo, hi))


def _brief(m: dict | None) -> dict | None:
    if not m:
        return None
    return {"episodes": m["episodes"], "psnr_mean": round(float(np.mean(m["psnr"])), 3),
            "copy_psnr_mean": round(float(np.mean(m["copy_psnr"])), 3),
            "psnr": [round(x, 3) for x in m["psnr"]], "copy_psnr": [round(x, 3) for x in m["copy_psnr"]]}
