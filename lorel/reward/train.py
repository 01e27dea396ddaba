"""Reward classifier training: reads top to bottom, every knob in ``TrainConfig``.

Run folder::

    best/   checkpoint with the best held-out accuracy (the paper's rule)
    last/   latest checkpoint + train_state.pt (exact resume)
    metrics.csv, learning_curve.png, split.json

Under ``torchrun`` (WORLD_SIZE > 1) it trains with DistributedDataParallel:
gloo on CPU, NCCL on GPUs; every rank draws its own batches (seed + rank),
rank 0 evaluates and writes. The effective batch is world_size x batch.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import random
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F
from tqdm import tqdm

from ..text import ScratchTextEncoder, TextEncoder
from .augment import PairAugment
from .checkpoint import find_checkpoint, load_checkpoint, load_train_state, save_checkpoint
from .model import RewardClassifier
from .sampler import (DIFFERENT, FLIPPED, POSITIVE, PairBatch, PairSampler, RewardData, RewardDataError, eval_pairs,
                      gather_frames)

PAPER_LR = 1e-5


@dataclass
class TrainConfig:
    snapshot: str = ""
    out: str = "runs/reward"
    steps: int = 3000
    n_pos: int = 32  # positives per batch; batch = 3 x n_pos (32 + 64 as the original)
    lr: float = 1e-3  # paper: 1e-5 for ~400k steps; our CPU runs are ~300x shorter (--lr 1e-5 for the paper)
    weight_decay: float = 0.0
    alpha: float = 0.0  # noisy-positive window; 0 in simulation, 0.25 on robot data
    flipped_negatives: bool = True
    different_negatives: bool = True
    filter_do_nothing: bool = True  # drop rows flagged "did nothing" / "can't tell"
    pretrained_lm: bool = True  # False = "-PM": a scratch text encoder trained with the classifier
    text_encoder: str | None = None  # HF name or folder; default all-MiniLM-L6-v2 from its wheel
    pooling: str = "mean"
    scratch_text_dim: int = 128
    augment: bool = True
    jitter: float = 0.02
    translate: float = 0.1
    scale: tuple[float, float] = (0.9, 1.1)
    rotate: float = 0.0  # the original code also rotated up to 20 degrees
    text_noise: float = 0.1
    latent: int = 128
    dropout: float = 0.2
    test_fraction: float = 0.1
    split_seed: int = 0
    seed: int = 0
    eval_every: int = 100
    eval_rows: int = 400  # label rows per split in the fixed evaluation sets (x3 pairs)
    device: str = "auto"
    threads: int = 0  # torch threads; 0 keeps torch's default
    max_minutes: float = 0.0  # stop (and save) after this much wall time; 0 = no limit
    resume: bool = False
    text_cache: bool = True  # False re-encodes each batch's text (the original's way; for the benchmark)
    cache_dir: str | None = None
    progress: bool = True


METRIC_FIELDS = ["step", "samples", "elapsed_s", "lr", "batch_loss", "batch_acc",
                 "train_loss", "train_acc", "train_precision", "train_recall",
                 "test_loss", "test_acc", "test_precision", "test_recall",
                 "test_acc_positive", "test_acc_different", "test_acc_flipped"]


def binary_metrics(logits: torch.Tensor, labels: torch.Tensor, kinds: torch.Tensor | None = None) -> dict:
    pred = logits > 0
    y = labels > 0.5
    tp = (pred & y).sum().item()
    out = {"loss": F.binary_cross_entropy_with_logits(logits, labels.float()).item(),
           "acc": (pred == y).float().mean().item(),
           "precision": tp / max(1, pred.sum().item()),
           "recall": tp / max(1, y.sum().item())}
    if kinds is not None:
        for k, name in ((POSITIVE, "positive"), (DIFFERENT, "different"), (FLIPPED, "flipped")):
            m = kinds == k
            out[f"acc_{name}"] = (pred[m] == y[m]).float().mean().item() if m.any() else float("nan")
    return out


def images_to_tensor(x: np.ndarray, device) -> torch.Tensor:
    """uint8 (B, V, H, W, 3) -> float (B, V, 3, H, W) in [0, 1]."""
    return torch.from_numpy(x).to(device, non_blocking=True).permute(0, 1, 4, 2, 3).float().div_(255.0)


def _dist_info() -> tuple[int, int, int]:
    ws = int(os.environ.get("WORLD_SIZE", "1"))
    return ws, int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


class Trainer:
    def __init__(self, cfg: TrainConfig):
        self.cfg = cfg
        self.world, self.rank, local = _dist_info()
        if cfg.threads > 0:
            torch.set_num_threads(cfg.threads)
        dev = cfg.device
        if dev == "auto":
            dev = "cuda" if torch.cuda.is_available() else "cpu"
        if dev == "cuda" and self.world > 1:
            dev = f"cuda:{local}"
            torch.cuda.set_device(local)
        self.device = torch.device(dev)
        self.distributed = self.world > 1
        if self.distributed and not dist.is_initialized():
            dist.init_process_group("nccl" if self.device.type == "cuda" else "gloo")
        self.is_main = self.rank == 0
        self.out = Path(cfg.out)

        # Data: label rows, split, samplers, fixed evaluation sets.
        self.data = RewardData(cfg.snapshot, filter_do_nothing=cfg.filter_do_nothing,
                               test_fraction=cfg.test_fraction, split_seed=cfg.split_seed)
        self.sampler = PairSampler(self.data, "train", n_pos=cfg.n_pos, alpha=cfg.alpha,
                                   flipped_negatives=cfg.flipped_negatives,
                                   different_negatives=cfg.different_negatives,
                                   seed=cfg.seed * 1000 + self.rank)
        self.eval_sets = {"train": eval_pairs(self.data, "train", max_rows=cfg.eval_rows, seed=cfg.split_seed + 1)}
        if not len(self.data.split_rows["test"]):
            raise RewardDataError(f"{self.data.snapshot.path}: the held-out split ({len(self.data.test_episodes)} "
                                  f"episodes) has no usable label rows; use more episodes or a larger --test-fraction")
        self.eval_sets["test"] = eval_pairs(self.data, "test", max_rows=cfg.eval_rows, seed=cfg.split_seed + 2)

        # Text: a frozen encoder whose embeddings of every instruction are computed once, or the -PM encoder.
        torch.manual_seed(cfg.seed)  # same initial weights on every rank
        self.encoder = None
        scratch = None
        if cfg.pretrained_lm:
            self.encoder = TextEncoder(cfg.text_encoder, cfg.pooling, cache_dir=cfg.cache_dir)
            if self.is_main or not self.distributed:
                table = self.encoder.encode(self.data.instructions)
            if self.distributed:
                dist.barrier()  # rank 0 filled the disk cache; the others read it
                if not self.is_main:
                    table = self.encoder.encode(self.data.instructions)
            self.text_table = table.to(self.device)
            text_dim, text_desc = self.encoder.dim, self.encoder.describe()
        else:
            train_instr = np.unique(self.data.row_instruction[self.data.split_rows["train"]])
            scratch = ScratchTextEncoder.from_instructions([self.data.instructions[i] for i in train_instr],
                                                           dim=cfg.scratch_text_dim)
            text_dim, text_desc = scratch.dim, None
        self.model = RewardClassifier(text_dim, views=self.data.views, image_size=self.data.image_size,
                                      latent=cfg.latent, dropout=cfg.dropout, text_encoder=scratch).to(self.device)
        self.text_desc = text_desc or scratch.describe()
        self.net = self.model
        if self.distributed:
            from torch.nn.parallel import DistributedDataParallel as DDP

            self.net = DDP(self.model, device_ids=[self.device.index] if self.device.type == "cuda" else None)
        self.opt = torch.optim.Adam(self.model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.augment = PairAugment(cfg.jitter, cfg.translate, tuple(cfg.scale), cfg.rotate) if cfg.augment else None
        torch.manual_seed(cfg.seed * 1000 + 1 + self.rank)  # per-rank augmentation / dropout / noise streams
        random.seed(cfg.seed * 1000 + self.rank)

        self.step = 0
        self.samples = 0
        self.best = {"test_acc": -1.0, "step": 0}
        self.acc_sums = [0.0, 0.0, 0]  # running batch loss, batch acc, batches since the last log row
        self.rows: list[dict] = []
        self.elapsed_before = 0.0
        self._prepare_out()

    # -- run folder / resume -------------------------------------------------------------------------
    def _prepare_out(self) -> None:
        last = self.out / "last"
        has_last = (last / "config.json").is_file() or any(self.out.glob(".last.old-*"))
        if self.cfg.resume and has_last:
            self._resume(find_checkpoint(self.out, "last"))
        elif has_last:
            raise FileExistsError(f"{self.out}: already holds a run; pass --resume to continue it or choose "
                                  f"another --out")
        elif self.is_main:
            self.out.mkdir(parents=True, exist_ok=True)
            _atomic_write(self.out / "split.json", json.dumps(
                {"snapshot": str(self.data.snapshot.path), "content_hash": self.data.snapshot.content_hash,
                 "split_seed": self.cfg.split_seed, "test_episodes": self.data.test_episodes.tolist(),
                 **self.data.summary()}, indent=2))
        if self.distributed:
            dist.barrier()

    def _resume(self, folder: Path) -> None:
        model, config, _ = load_checkpoint(folder, device="cpu")
        if config["snapshot"]["content_hash"] != self.data.snapshot.content_hash:
            raise ValueError(f"{folder}: was trained on snapshot {config['snapshot']['content_hash'][:12]}, "
                             f"not {self.data.snapshot.content_hash[:12]} ({self.data.snapshot.path})")
        self.model.load_state_dict(model.state_dict())
        st = load_train_state(folder)
        if st["world_size"] != self.world:
            raise ValueError(f"{folder}: saved with {st['world_size']} process(es), resuming with {self.world}")
        self.opt.load_state_dict(st["optimizer"])
        self.step, self.samples = st["step"], st["samples"]
        self.best, self.acc_sums, self.elapsed_before = st["best"], list(st["acc_sums"]), st["elapsed_s"]
        r = st["rng"][self.rank]
        self.sampler.set_state(r["sampler"])
        torch.set_rng_state(r["torch"])
        random.setstate(tuple(_untuple(r["python"])))
        if "cuda" in r and self.device.type == "cuda":
            torch.cuda.set_rng_state(r["cuda"], self.device)
        csv_path = self.out / "metrics.csv"
        if csv_path.is_file():
            with open(csv_path, newline="") as f:
                self.rows = [row for row in csv.DictReader(f) if int(row["step"]) <= self.step]

    def _rng_state(self) -> dict:
        r = {"sampler": self.sampler.state(), "torch": torch.get_rng_state(), "python": list(_tolist(random.getstate()))}
        if self.device.type == "cuda":
            r["cuda"] = torch.cuda.get_rng_state(self.device)
        return r

    def checkpoint_config(self, metrics: dict) -> dict:
        snap = self.data.snapshot
        hp = asdict(self.cfg)
        return {"model": self.model.hparams, "text_encoder": self.text_desc, "cameras": snap.cameras,
                "snapshot": {"path": str(snap.path), "content_hash": snap.content_hash},
                "hyperparameters": hp, "step": self.step, "samples": self.samples, "world_size": self.world,
                "metrics": metrics, "best": self.best,
                "split": {"seed": self.cfg.split_seed, "test_episodes": self.data.test_episodes.tolist()}}

    def save(self, metrics: dict, best: bool) -> None:
        """Collective under DDP (gathers every rank's RNG state); only rank 0 writes."""
        rng = [self._rng_state()]
        if self.distributed:
            rng = [None] * self.world
            dist.all_gather_object(rng, self._rng_state())
        if not self.is_main:
            return
        cfg = self.checkpoint_config(metrics)
        if best:
            save_checkpoint(self.out / "best", self.model, cfg)
        state = {"optimizer": self.opt.state_dict(), "step": self.step, "samples": self.samples,
                 "best": self.best, "acc_sums": self.acc_sums, "elapsed_s": self.elapsed(), "rng": rng,
                 "world_size": self.world}
        save_checkpoint(self.out / "last", self.model, cfg, train_state=state)

    # -- one step -------------------------------------------------------------------------------------
    def batch_inputs(self, batch: PairBatch, train: bool):
        s0, s = gather_frames(self.data.frames, batch)
        s0, s = images_to_tensor(s0, self.device), images_to_tensor(s, self.device)
        if train and self.augment is not None:
            s0, s = self.augment(s0, s)
        kw = {}
        if self.encoder is None:
            uniq, rows = np.unique(batch.instruction, return_inverse=True)
            ids, lengths = self.model.text.token_ids([self.data.instructions[i] for i in uniq])
            kw["tokens"] = (ids.to(self.device), lengths, torch.from_numpy(rows).to(self.device))
        elif self.cfg.text_cache:
            kw["text_emb"] = self.text_table[torch.from_numpy(batch.instruction).to(self.device)]
        else:
            kw["text_emb"] = self.encoder.encode_uncached([self.data.instructions[i] for i in batch.instruction]
                                                          ).to(self.device)
        return s0, s, kw

    def train_step(self) -> tuple[float, float]:
        self.net.train()
        batch = self.sampler.sample()
        s0, s, kw = self.batch_inputs(batch, train=True)
        labels = torch.from_numpy(batch.label).to(self.device)
        logits = self.net(s0, s, text_noise=self.cfg.text_noise, **kw)
        loss = F.binary_cross_entropy_with_logits(logits, labels)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        self.step += 1
        self.samples += len(batch) * self.world
        acc = ((logits.detach() > 0) == (labels > 0.5)).float().mean().item()
        self.acc_sums[0] += loss.item()
        self.acc_sums[1] += acc
        self.acc_sums[2] += 1
        return loss.item(), acc

    @torch.no_grad()
    def evaluate(self, split: str, chunk: int = 256) -> dict:
        self.model.eval()
        ev = self.eval_sets[split]
        logits = []
        for i in range(0, len(ev), chunk):
            s0, s, kw = self.batch_inputs(ev.subset(slice(i, i + chunk)), train=False)
            logits.append(self.model(s0, s, **kw).cpu())
        self.model.train()
        return binary_metrics(torch.cat(logits), torch.from_numpy(ev.label), torch.from_numpy(ev.kind))

    # -- loop -----------------------------------------------------------------------------------------
    def elapsed(self) -> float:
        return self.elapsed_before + time.monotonic() - self._t0

    def log(self) -> dict:
        n = max(1, self.acc_sums[2])
        row = {"step": self.step, "samples": self.samples, "elapsed_s": round(self.elapsed(), 1),
               "lr": self.opt.param_groups[0]["lr"], "batch_loss": self.acc_sums[0] / n,
               "batch_acc": self.acc_sums[1] / n}
        for k, v in self.evaluate("train").items():
            if not k.startswith("acc_"):
                row[f"train_{k}"] = v
        for k, v in self.evaluate("test").items():
            row[f"test_{k}"] = v
        self.acc_sums = [0.0, 0.0, 0]
        self.rows.append(row)
        self._write_metrics()
        return row

    def _write_metrics(self) -> None:
        import io

        buf = io.StringIO()
        w = csv.DictWriter(buf, METRIC_FIELDS, extrasaction="ignore")
        w.writeheader()
        for r in self.rows:
            w.writerow({k: r.get(k, "") for k in METRIC_FIELDS})
        _atomic_write(self.out / "metrics.csv", buf.getvalue())
        plot_learning_curve(self.rows, self.out / "learning_curve.png", best_step=self.best.get("step"))

    def run(self) -> dict:
        cfg = self.cfg
        self._t0 = time.monotonic()
        deadline = cfg.max_minutes * 60 if cfg.max_minutes > 0 else math.inf
        bar = tqdm(total=cfg.steps, initial=self.step, desc="reward", unit="step",
                   disable=not (cfg.progress and self.is_main))
        stopped = "steps"
        try:
            while self.step < cfg.steps:
                loss, acc = self.train_step()
                bar.update()
                bar.set_postfix(loss=f"{loss:.3f}", acc=f"{acc:.2f}", refresh=False)
                stop = self.elapsed() >= deadline
                if self.distributed:  # rank 0's clock decides for everyone
                    flag = torch.tensor([float(stop)])
                    dist.broadcast(flag, 0)
                    stop = bool(flag.item())
                if self.step % cfg.eval_every == 0 or self.step == cfg.steps or stop:
                    self._log_and_save()
                if stop:
                    stopped = "time"
                    break
        except KeyboardInterrupt:
            if not self.distributed and self.step > 0:  # keep the work: --resume continues from here
                bar.close()
                print(f"interrupted at step {self.step}; saving {self.out / 'last'}")
                self._log_and_save()
            raise
        finally:
            bar.close()
        summary = {"step": self.step, "stopped": stopped, "best": self.best,
                   "last": self.rows[-1] if self.rows else None, "out": str(self.out)}
        if self.distributed:
            summary["ddp"] = self._check_sync()
            if self.is_main:
                _atomic_write(self.out / "ddp.json", json.dumps(summary["ddp"], indent=2))
        if self.is_main:
            _atomic_write(self.out / "summary.json", json.dumps(summary, indent=2, default=float))
        return summary

    def _log_and_save(self) -> None:
        metrics = self.log() if self.is_main else {}
        improved = False
        if self.is_main and metrics.get("test_acc", -1.0) > self.best["test_acc"]:
            self.best = {"test_acc": metrics["test_acc"], "step": self.step}
            improved = True
            self._write_metrics()  # re-plot with the new best marker
        self.save(metrics, best=improved)
        if self.distributed:
            dist.barrier()

    def _check_sync(self) -> dict:
        """Every rank should hold identical weights if gradients were all-reduced."""
        vec = torch.cat([p.detach().float().flatten().cpu() for p in self.model.parameters()])
        digest = torch.tensor([vec.sum().item(), (vec * vec).sum().item(), vec[::97].sum().item()],
                              dtype=torch.float64)
        all_d = [torch.zeros_like(digest) for _ in range(self.world)]
        dist.all_gather(all_d, digest)
        same = all(torch.equal(d, all_d[0]) for d in all_d)
        return {"world_size": self.world, "params_in_sync": same, "backend": dist.get_backend(),
                "digests": [d.tolist() for d in all_d]}


def _tolist(x):
    return [_tolist(v) for v in x] if isinstance(x, (tuple, list)) else x


def _untuple(x):
    return tuple(_untuple(v) for v in x) if isinstance(x, list) else x


def train(cfg: TrainConfig) -> dict:
    trainer = Trainer(cfg)
    try:
        return trainer.run()
    finally:
        if trainer.distributed and dist.is_initialized():
            dist.destroy_process_group()


def plot_learning_curve(rows: list[dict], path: Path, best_step: int | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not rows:
        return

    def col(name):
        return [float(r[name]) if r.get(name) not in (None, "") else float("nan") for r in rows]

    steps = [int(r["step"]) for r in rows]
    fig, ax = plt.subplots(1, 3, figsize=(13, 3.6))
    for name, label in (("batch_loss", "train batches (augmented)"), ("train_loss", "train (fixed set)"),
                        ("test_loss", "held-out")):
        ax[0].plot(steps, col(name), label=label)
    ax[0].set_title("BCE loss")
    for name, label in (("batch_acc", "train batches"), ("train_acc", "train"), ("test_acc", "held-out")):
        ax[1].plot(steps, col(name), label=label)
    if best_step:
        ax[1].axvline(best_step, color="gray", ls=":", label=f"best (step {best_step})")
    ax[1].set_title("accuracy")
    for name, label in (("test_precision", "held-out precision"), ("test_recall", "held-out recall"),
                        ("test_acc_different", "held-out acc: diff-instr neg"),
                        ("test_acc_flipped", "held-out acc: flipped neg")):
        ax[2].plot(steps, col(name), label=label)
    ax[2].set_title("held-out detail")
    for a in ax:
        a.set_xlabel("step")
        a.grid(alpha=0.3)
        a.legend(fontsize=7)
    fig.tight_layout()
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    os.replace(tmp, path)


def config_fields() -> list[dataclasses.Field]:
    return list(dataclasses.fields(TrainConfig))


__all__ = ["PAPER_LR", "TrainConfig", "Trainer", "binary_metrics", "plot_learning_curve", "train"]
