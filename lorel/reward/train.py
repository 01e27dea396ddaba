"""Reward classifier training: the reward family of the shared loop (lorel.core.loop), every knob in ``TrainConfig``.

Run folder (lorel.core.checkpoint)::

    best/   the checkpoint with the best validation score (``select``, balanced accuracy by default)
    last/   the latest checkpoint + train_state.pt (exact resume)
    metrics.csv, learning_curve.png, summary.json (with the test-split figures of best/)

A step draws ``n_pos`` positives and ``2 n_pos`` negatives (docs/protocol.md, "Sampler"), augments
s0 and s alike, adds noise to the text embedding and takes an Adam step on the BCE loss. Under
``torchrun`` every rank draws its own batches; the effective batch is world_size x 3 n_pos.

Why balanced accuracy picks best/: the validation pairs are 1 positive to 2 negatives, so a classifier
stuck at the class prior (always "no") scores 0.67 raw accuracy, and in short runs raw accuracy picked
such checkpoints over ones that had begun to separate the classes; balanced accuracy gives any constant
predictor 0.5 whatever the mix.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F

from ..core.images import to_float_images
from ..core.labels import FILTER_MODES
from ..core.loop import RunConfig, RunContext, StepRNG, TrainingError, run_training
from ..text import ScratchTextEncoder, TextEncoder
from .augment import PairAugment
from .model import RewardClassifier
from .predicted import PredictedFramesError, predicted_finals, put_predicted
from .sampler import DIFFERENT, FLIPPED, POSITIVE, PairBatch, PairSampler, RewardData, RewardDataError, eval_pairs, \
    gather_frames

SELECT = {"bal_acc": "max", "acc": "max", "auc": "max", "loss": "min", "pred_bal_acc": "max", "pred_auc": "max"}
# The validation figures on predicted last frames (with --predicted-frames), logged with a val_pred_ prefix.
PRED_FIELDS = ("loss", "acc", "bal_acc", "auc", "acc_positive", "acc_different", "acc_flipped")


@dataclass
class TrainConfig(RunConfig):
    steps: int = 3000
    n_pos: int = 32  # positives per batch; batch = 3 x n_pos (32 + 64 as the original)
    lr: float = 1e-3  # paper: 1e-5 for ~400k steps; our CPU runs are ~300x shorter (--lr 1e-5 for the paper)
    weight_decay: float = 0.0
    alpha: float = 0.0  # noisy-positive window; 0 in simulation, 0.25 on robot data
    flipped_negatives: bool = True
    different_negatives: bool = True
    hard_negatives: float = 0.0  # share of different-instruction negatives drawn as near misses (not the paper's)
    filter_do_nothing: str = "auto"  # drop flagged label rows: auto (crowd rows only), on, off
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
    conv_width: float = 1.0  # channel multiplier of the conv stack (1: the paper's; smaller trains faster)
    select: str = "bal_acc"  # validation metric that picks best/: bal_acc, acc, auc or loss
    eval_every: int = 100
    eval_rows: int = 400  # label rows per split in the fixed evaluation sets (x3 pairs)
    text_cache: bool = True  # False re-encodes each batch's text (the original's way; for the benchmark)
    cache_dir: str | None = None
    # Toward the planner's inputs (lorel.reward.predicted; not the paper's): a dynamics checkpoint whose predicted
    # last frame replaces an episode's real one in this share of training pairs, alike for every kind of pair
    predicted_frames: str | None = None
    predicted_share: float = 0.5

    CHOICES: ClassVar[dict] = {**RunConfig.CHOICES, "filter_do_nothing": FILTER_MODES, "select": tuple(SELECT),
                               "pooling": ("mean", "cls", "last_token")}
    RESUMABLE: ClassVar[tuple[str, ...]] = RunConfig.RESUMABLE + ("text_cache", "cache_dir")


METRIC_KINDS = ((POSITIVE, "positive"), (DIFFERENT, "different"), (FLIPPED, "flipped"))


def roc_auc_rows(scores: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """Mann-Whitney AUC (average ranks for ties) of each row of ``scores`` (R, N) against ``labels`` (R, N)
    bool; NaN where a row has one class only."""
    from scipy.stats import rankdata

    scores, labels = np.asarray(scores, np.float64), np.asarray(labels).astype(bool)
    ranks = rankdata(scores, axis=1)
    pos = labels.sum(1).astype(np.float64)
    neg = labels.shape[1] - pos
    u = (ranks * labels).sum(1) - pos * (pos + 1) / 2
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where((pos > 0) & (neg > 0), u / (pos * neg), np.nan)


def roc_auc(scores: np.ndarray, labels: np.ndarray) -> float:
    """Mann-Whitney AUC with average ranks for ties; NaN when one class is absent."""
    return float(roc_auc_rows(np.asarray(scores)[None], np.asarray(labels)[None])[0])


def binary_metrics(logits: torch.Tensor, labels: torch.Tensor, kinds: torch.Tensor | None = None) -> dict:
    """Loss, accuracy, balanced accuracy, precision, recall (and accuracy per pair kind) at logit 0, and AUC.

    ``left_prior`` is 1 when the classifier separates the classes: its AUC at least two standard errors above
    the 0.5 of a classifier that does not (the Mann-Whitney null: var = (n+ + n- + 1) / (12 n+ n-)) and logits
    that are not constant. Threshold-free on purpose: a classifier that ranks positives above negatives but
    has not yet pushed them over 0.5 has left the prior, though its balanced accuracy at 0.5 is still 0.5.
    """
    pred = logits > 0
    y = labels > 0.5
    tp = (pred & y).sum().item()
    n_pos, n_neg = int(y.sum().item()), int((~y).sum().item())
    tpr = tp / max(1, n_pos)
    tnr = (~pred & ~y).sum().item() / max(1, n_neg)
    auc = roc_auc(logits.detach().cpu().numpy(), y.cpu().numpy())
    se = math.sqrt((n_pos + n_neg + 1) / (12 * max(1, n_pos) * max(1, n_neg)))
    std = logits.float().std().item() if len(logits) > 1 else 0.0
    out = {"loss": F.binary_cross_entropy_with_logits(logits, labels.float()).item(),
           "acc": (pred == y).float().mean().item(), "bal_acc": 0.5 * (tpr + tnr), "auc": auc,
           "precision": tp / max(1, pred.sum().item()), "recall": tpr, "logit_std": std,
           "left_prior": float(auc >= 0.5 + 2 * se and std > 1e-3)}
    if kinds is not None:
        for k, name in METRIC_KINDS:
            m = kinds == k
            out[f"acc_{name}"] = (pred[m] == y[m]).float().mean().item() if m.any() else float("nan")
    return out


def images_to_tensor(x: np.ndarray, device) -> torch.Tensor:
    """uint8 (B, V, H, W, 3) -> float (B, V, 3, H, W) in [0, 1] (lorel.core.images)."""
    return to_float_images(x, device)


class RewardFamily:
    name = "reward"
    compile_pays = True  # lorel.core.loop.COMPILE_MIN_STEPS
    train_fields = ["batch_loss", "batch_acc", "train_loss", "train_acc", "train_bal_acc"]
    val_fields = ["loss", "acc", "bal_acc", "auc", "precision", "recall", "acc_positive", "acc_different",
                  "acc_flipped", "logit_std", "left_prior"]
    panels = [("BCE loss", ["batch_loss", "train_loss", "val_loss"]),
              ("accuracy, AUC", ["batch_acc", "train_acc", "val_acc", "train_bal_acc", "val_bal_acc", "val_auc"]),
              ("validation detail", ["val_precision", "val_recall", "val_acc_different", "val_acc_flipped"])]

    def __init__(self, ctx: RunContext):
        cfg: TrainConfig = ctx.cfg
        if cfg.select not in SELECT:
            raise TrainingError(f"select must be one of {', '.join(SELECT)}, got {cfg.select!r}")
        self.select, self.select_mode = cfg.select, SELECT[cfg.select]
        self.cfg, self.device, info = cfg, ctx.device, ctx.info
        self.amp = ctx.autocast
        self.data = RewardData(ctx.snapshot, filter_do_nothing=cfg.filter_do_nothing, split=ctx.split)
        self.sampler = PairSampler(self.data, "train", n_pos=cfg.n_pos, alpha=cfg.alpha,
                                   flipped_negatives=cfg.flipped_negatives,
                                   different_negatives=cfg.different_negatives,
                                   hard_negatives=cfg.hard_negatives, seed=cfg.seed)
        self.examples_per_step = self.sampler.batch_size * info.world
        if not len(self.data.split_rows["val"]):
            raise RewardDataError(f"{self.data.snapshot.path}: the validation split ({len(self.data.val_episodes)} "
                                  "episodes) has no usable label rows; use more episodes or a larger --val-fraction")
        seeds = {"train": cfg.split_seed + 1, "val": cfg.split_seed + 2, "test": cfg.split_seed + 3}
        self.eval_sets = {s: eval_pairs(self.data, s, max_rows=cfg.eval_rows, seed=seeds[s])
                          for s in ("train", "val", "test") if len(self.data.split_rows[s])}
        self.predicted, self.predicted_hash = self._predicted_frames(ctx)
        if self.predicted is not None:
            self.val_fields = self.val_fields + [f"pred_{k}" for k in PRED_FIELDS]

        # Text: a frozen encoder whose embeddings of every instruction are computed once, or the -PM encoder.
        self.encoder, scratch = None, None
        if cfg.pretrained_lm:
            self.encoder = TextEncoder(cfg.text_encoder, cfg.pooling, cache_dir=cfg.cache_dir)
            if info.is_main:
                table = self.encoder.encode(self.data.instructions)
            if info.distributed:
                dist.barrier()  # rank 0 filled the disk cache; the others read it
                if not info.is_main:
                    table = self.encoder.encode(self.data.instructions)
            self.text_table = table.to(self.device)
            text_dim, self.text_desc = self.encoder.dim, self.encoder.describe()
        else:
            train_instr = np.unique(self.data.row_instruction[self.data.split_rows["train"]])
            scratch = ScratchTextEncoder.from_instructions([self.data.instructions[i] for i in train_instr],
                                                           dim=cfg.scratch_text_dim)
            text_dim, self.text_desc = scratch.dim, scratch.describe()
        self.model = RewardClassifier(text_dim, views=self.data.views, image_size=self.data.image_size,
                                      latent=cfg.latent, dropout=cfg.dropout, text_encoder=scratch,
                                      conv_width=cfg.conv_width).to(self.device)
        self.opt = torch.optim.Adam(self.model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.augment = PairAugment(cfg.jitter, cfg.translate, tuple(cfg.scale), cfg.rotate) if cfg.augment else None
        self.best_val: dict = {}

    def _predicted_frames(self, ctx: RunContext):
        cfg, info = self.cfg, ctx.info
        if not cfg.predicted_frames:
            if cfg.select.startswith("pred_"):
                raise TrainingError(f"--select {cfg.select} scores predicted frames; it needs --predicted-frames")
            return None, ""
        if not 0.0 < cfg.predicted_share <= 1.0:
            raise TrainingError(f"predicted_share must be in (0, 1], got {cfg.predicted_share}")
        try:
            if info.is_main:
                frames, digest = predicted_finals(ctx.snapshot, cfg.predicted_frames, cfg.out, progress=cfg.progress)
            if info.distributed:
                dist.barrier()  # rank 0 wrote the cache; the others read it
                if not info.is_main:
                    frames, digest = predicted_finals(ctx.snapshot, cfg.predicted_frames, cfg.out)
        except PredictedFramesError as exc:
            raise TrainingError(str(exc)) from exc
        return frames, digest

    def _substitute(self, batch: PairBatch, s0: np.ndarray, s: np.ndarray, share: float,
                    rng: np.random.Generator | None) -> None:
        """In place: the real last frame of a pair's episode becomes its predicted one, in ``share`` of the pairs
        (all when ``rng`` is None), alike for every kind of pair, so that blur says nothing about the label."""
        pick = None if rng is None else rng.random(len(batch)) < share
        put_predicted(s0, s, batch, self.predicted, self.data.num_frames - 1, pick)

    # -- one step -----------------------------------------------------------------------------------------------
    def text_inputs(self, batch: PairBatch) -> dict:
        if self.encoder is None:
            uniq, rows = np.unique(batch.instruction, return_inverse=True)
            ids, lengths = self.model.text.token_ids([self.data.instructions[i] for i in uniq])
            return {"tokens": (ids.to(self.device), lengths, torch.from_numpy(rows).to(self.device))}
        if self.cfg.text_cache:
            return {"text_emb": self.text_table[torch.from_numpy(batch.instruction).to(self.device)]}
        return {"text_emb": self.encoder.encode_uncached([self.data.instructions[i] for i in batch.instruction],
                                                         batched=True).to(self.device)}

    def batch_inputs(self, batch: PairBatch, train: bool, generator: torch.Generator | None = None,
                     predicted: str | None = None):
        s0, s = self.images(*self.frames_to_device(batch, predicted), train, generator)
        return s0, s, self.text_inputs(batch)

    def frames_to_device(self, batch: PairBatch, predicted: str | None = None,
                         rng: np.random.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """The batch's uint8 frames (B, V, H, W, 3) on the device (pinned first on CUDA, so the copy overlaps).
        ``predicted``: "share" puts predicted last frames in cfg.predicted_share of the pairs (drawn from ``rng``),
        "all" in every pair (``_substitute``)."""
        s0, s = gather_frames(self.data.frames, batch)
        if predicted is not None and self.predicted is not None:
            self._substitute(batch, s0, s, self.cfg.predicted_share, rng if predicted == "share" else None)
        s0, s = torch.from_numpy(s0), torch.from_numpy(s)
        if self.device.type == "cuda":
            s0, s = s0.pin_memory(), s.pin_memory()
        return s0.to(self.device, non_blocking=True), s.to(self.device, non_blocking=True)

    def images(self, s0: torch.Tensor, s: torch.Tensor, train: bool, generator: torch.Generator | None = None):
        """uint8 frames -> float (B, V, 3, H, W) in [0, 1], augmented alike in training."""
        s0, s = to_float_images(s0), to_float_images(s)
        if train and self.augment is not None:
            s0, s = self.augment(s0, s, generator)
        return s0, s

    def fetch(self, step: int, rng: StepRNG):
        """What the next step needs that does not touch the model: indices, frames, labels, text (may run in the
        loop's prefetch thread; only ``rng``'s numpy stream is used)."""
        batch = self.sampler.sample(rng.numpy)
        s0, s = self.frames_to_device(batch, "share", rng.numpy)
        return s0, s, self.text_inputs(batch), torch.from_numpy(batch.label).to(self.device)

    def train_step(self, net, step: int, rng: StepRNG, fetched=None) -> dict:
        s0, s, kw, labels = fetched if fetched is not None else self.fetch(step, rng)
        s0, s = self.images(s0, s, True, rng.torch)
        with self.amp():
            logits = net(s0, s, text_noise=self.cfg.text_noise, **kw).float()
            loss = F.binary_cross_entropy_with_logits(logits, labels)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        acc = ((logits.detach() > 0) == (labels > 0.5)).float().mean().item()
        return {"batch_loss": loss.item(), "batch_acc": acc}

    @torch.no_grad()
    def validate(self, split: str, chunk: int = 256, predicted_too: bool = True) -> dict:
        """The split's fixed pairs on real frames and, with --predicted-frames (unless ``predicted_too`` is off),
        again with every last frame predicted (``pred_`` keys)."""
        if split not in self.eval_sets:
            return {}
        self.model.eval()
        ev = self.eval_sets[split]
        out = {}
        for predicted, prefix in ((None, ""), ("all", "pred_")):
            if predicted and (self.predicted is None or not predicted_too):
                continue
            logits = []
            for i in range(0, len(ev), chunk):
                s0, s, kw = self.batch_inputs(ev.subset(slice(i, i + chunk)), train=False, predicted=predicted)
                logits.append(self.model(s0, s, **kw).float().cpu())
            m = binary_metrics(torch.cat(logits), torch.from_numpy(ev.label), torch.from_numpy(ev.kind))
            out.update(m if not prefix else {prefix + k: m[k] for k in PRED_FIELDS})
        return out

    def extra_eval(self) -> dict:
        """The fixed training-set pairs, unaugmented: logged beside validation to show over-fitting."""
        m = self.validate("train", predicted_too=False)
        return {f"train_{k}": m[k] for k in ("loss", "acc", "bal_acc")}

    # -- what the loop saves ------------------------------------------------------------------------------------
    def checkpoint_config(self) -> dict:
        return {"model": self.model.hparams, "text_encoder": self.text_desc, "data": self.summary()["data"]}

    def extra_state(self) -> dict:
        return {}

    def load_extra_state(self, state: dict) -> None:
        pass

    def summary(self) -> dict:
        data = self.data.summary()
        if self.predicted is not None:
            data["predicted_frames"] = {"dynamics_hash": self.predicted_hash, "share": self.cfg.predicted_share}
        return {"data": data}


def train(cfg: TrainConfig, resume: bool | None = None) -> dict:
    """Train as ``cfg`` says (``resume`` overrides cfg.resume). The summary says, under ``left_prior``, whether
    the best/ checkpoint's classifier separates the classes on validation (see ``binary_metrics``)."""
    if resume is not None:
        cfg.resume = resume
    return run_training(cfg, RewardFamily)


class Trainer:
    """The reward family with its data and model built but no loop: what the throughput benchmark steps."""

    def __init__(self, cfg: TrainConfig):
        from ..core.loop import build_family

        self.family, _ = build_family(cfg, RewardFamily)
        self.step = 0

    def __getattr__(self, name):
        return getattr(self.__dict__["family"], name)

    def train_step(self) -> dict:
        from ..core.dist import step_seed

        seed = step_seed(self.family.cfg.seed, self.step)
        torch.manual_seed(seed)
        rng = StepRNG.of(seed)
        out = self.family.train_step(self.family.model, self.step, rng, self.family.fetch(self.step, rng))
        self.step += 1
        return out


__all__ = ["RewardFamily", "TrainConfig", "Trainer", "binary_metrics", "train"]
