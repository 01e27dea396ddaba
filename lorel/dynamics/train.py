"""Train the video predictor on the training episodes of a snapshot (no language).

The loop, checkpoints, resume, DDP and the split are lorel.core.loop's; this
module is the family: a step decodes ``decode_steps`` frames of each sequence
(the last one always) and regresses them by MSE, with a warm-up then cosine
learning rate. Under ``torchrun`` each process takes its share of the batch.

A model with a latent code (``--model '{"latent_dim": 8}'`` or ``--preset
stochastic``: StochasticLatentPredictor) draws z from its posterior given the
sequence's last frame and adds ``kl_weight`` x KL(q || N(0, I)) to the MSE, the
weight ramped up from 0 over the first ``kl_warmup`` of the run; validation
scores one prior draw (what the planner sees) and the posterior mean, and best/
is chosen on the validation loss at the full weight.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F

from ..core.images import to_float_images
from ..core.loop import RunConfig, RunContext, StepRNG, TrainingError, run_training
from .data import EpisodeTensors
from .metrics import evaluate_horizons
from .model import DecoderCompiled, DynamicsConfig, LatentRecurrentPredictor, model_for

PRESETS = {
    # what the project trains on CPU
    "small": {},
    # for tests: seconds per hundred steps
    "tiny": {"enc_channels": [8, 16, 16, 32], "dec_channels": [32, 16, 8, 8], "hidden": 64, "action_embed": 16},
    # small with an 8-d latent code per sequence (SV2P's kind of model)
    "stochastic": {"latent_dim": 8},
    # small with the running sum of the actions beside each action (DynamicsConfig.action_sums)
    "sums": {"action_sums": True},
    # small with the hand target's clipped walk beside each action (DynamicsConfig.hand_walk; simulated tabletop)
    "walk": {"hand_walk": True},
}


@dataclass
class TrainConfig(RunConfig):
    steps: int = 3000
    preset: str = "small"  # small, tiny, stochastic (a latent code), sums (action sums), walk (the hand's walk)
    model: dict = field(default_factory=dict)  # JSON overrides of the preset's DynamicsConfig
    batch_size: int = 32  # global, split across processes
    lr: float = 1e-3
    lr_final: float = 1e-4  # cosine decay to this
    warmup: int = 100  # linear warm-up steps (at most a tenth of the run; 0 = none)
    grad_clip: float = 1.0
    decode_steps: int = 6  # frames decoded (and scored) per sequence per step; the last step always
    val_episodes: int = 64  # held-out episodes scored at each evaluation
    eval_every: int = 200
    log_every: int = 25
    ckpt_every: int = 200
    kl_weight: float = 1e-4  # stochastic models: weight of KL (nats per sequence) against the per-pixel MSE
    kl_warmup: float = 0.25  # ... ramped linearly from 0 over this fraction of the steps
    hand_weight: float = 1.0  # hand_walk models: weight of the start estimate's squared error (box units)

    def model_config(self, views: int, image_size: int, action_dim: int) -> DynamicsConfig:
        if self.preset not in PRESETS:
            raise TrainingError(f"unknown preset {self.preset!r}; choose from {sorted(PRESETS)}")
        return DynamicsConfig.from_dict({**PRESETS[self.preset], **self.model, "views": views,
                                         "image_size": image_size, "action_dim": action_dim})

    def warmup_steps(self) -> int:
        return min(self.warmup, max(1, self.steps // 10)) if self.warmup else 0


def kl_weight_at(cfg: TrainConfig, step: int) -> float:
    ramp = cfg.kl_warmup * cfg.steps
    return cfg.kl_weight * (min(1.0, (step + 1) / ramp) if ramp >= 1 else 1.0)


def lr_at(cfg: TrainConfig, step: int) -> float:
    warm = cfg.warmup_steps()
    if step < warm:
        return cfg.lr * (step + 1) / warm
    frac = min(1.0, (step - warm) / max(1, cfg.steps - warm))
    return cfg.lr_final + 0.5 * (cfg.lr - cfg.lr_final) * (1 + math.cos(math.pi * frac))


class DynamicsFamily:
    name = "dynamics"
    train_fields = ["train_mse", "lr"]
    val_fields = ["mse", "psnr", "copy_psnr"]
    panels = [("MSE", ["train_mse", "val_mse"]), ("held-out PSNR, mean over the horizons (dB)",
                                                  ["val_psnr", "val_copy_psnr"])]
    log_panels = (0,)
    select, select_mode = "mse", "min"
    # --compile auto compiles the decoder only (DecoderCompiled): 4-12 s to compile here, about a tenth off a
    # fast step (benchmarks/train_speed.py --compile)
    compile_pays = True

    def __init__(self, ctx: RunContext):
        cfg: TrainConfig = ctx.cfg
        snap = ctx.snapshot
        self.cfg, self.device, self.amp = cfg, ctx.device, ctx.autocast
        n, views, nframes, h, w, _ = snap.frames.shape
        if h != w:
            raise TrainingError(f"{snap.path}: frames are {h}x{w}; the dynamics model needs square frames")
        self.steps_per_ep = nframes - 1
        if not 1 <= cfg.decode_steps <= self.steps_per_ep:
            raise TrainingError(f"decode_steps must be in 1..{self.steps_per_ep}")
        if cfg.batch_size % ctx.info.world:
            raise TrainingError(f"batch_size {cfg.batch_size} is not divisible by {ctx.info.world} processes")
        self.local_batch = cfg.batch_size // ctx.info.world
        self.examples_per_step = cfg.batch_size
        self.data = EpisodeTensors(snap, ctx.split.train)
        self.held = {s: EpisodeTensors(snap, ctx.split[s][: cfg.val_episodes]) if len(ctx.split[s]) else None
                     for s in ("val", "test")}
        if cfg.kl_weight < 0 or not 0 <= cfg.kl_warmup <= 1:
            raise TrainingError("kl_weight must be >= 0 and kl_warmup in [0, 1]")
        try:
            self.model = model_for(cfg.model_config(views, h, snap.actions.shape[2])).to(ctx.device)
        except ValueError as exc:
            raise TrainingError(f"dynamics model settings: {exc}") from exc
        self.latent = getattr(self.model, "latent_dim", 0)
        self.walk = self.model.cfg.hand_walk
        if self.walk:
            if cfg.hand_weight < 0:
                raise TrainingError("hand_weight must be >= 0")
            starts = self.hand_starts(snap)
            for part in [self.data, *self.held.values()]:
                if part is not None:
                    part.hand = starts[torch.as_tensor(part.indices)]
            self.train_fields = self.train_fields + ["train_hand_pct"]
            self.val_fields = self.val_fields + ["hand_pct"]
            self.panels = self.panels + [("hand start estimate, RMS error (% of the box's side)",
                                          ["train_hand_pct", "val_hand_pct"])]
        if self.latent:  # what this run logs and selects on beyond the deterministic model's
            self.train_fields = self.train_fields + ["train_kl", "kl_weight"]
            self.val_fields = self.val_fields + ["post_mse", "kl", "loss"]
            self.panels = [("MSE (val_mse: one prior draw of z)",
                            ["train_mse", "val_mse", "val_post_mse"]),
                           self.panels[1], ("KL(q || prior), nats per sequence", ["train_kl", "val_kl"])]
            self.select = "loss"
        self.opt = torch.optim.Adam(self.model.parameters(), lr=cfg.lr)
        self.last_horizons: dict = {}

    def hand_starts(self, snap) -> torch.Tensor:
        """Each episode's measured hand start in [0, 1] of the walk's box, (N, 3): forward kinematics of its
        first state (a hand_walk model's target for the context's estimate)."""
        from ..envs.tabletop import STATE_DIM, hand_positions

        if not isinstance(snap.mug_slides, str) or snap.states.shape[2] != STATE_DIM:
            raise TrainingError(f"{snap.path}: hand_walk needs a snapshot of the simulated tabletop (its states "
                                "give the hand's start by forward kinematics); this one is not")
        return self.model.to_box(torch.from_numpy(hand_positions(snap.states[:, 0], snap.mug_slides)))

    @staticmethod
    def hand_pct(err: torch.Tensor) -> float:
        """RMS error of a hand estimate in percent of the box's side, from its squared errors in box units (B,)."""
        return float(err.float().mean().sqrt() * 100)

    @staticmethod
    def compile_model(net):
        """What lorel.core.loop compiles for this family: the decoder, not the GRU loop (a model wrapped for
        several processes, --compile on only, is compiled whole)."""
        return DecoderCompiled(net) if isinstance(net, LatentRecurrentPredictor) else torch.compile(net)

    def fetch(self, step: int, rng: StepRNG):
        """Rows, decoded steps and the batch's tensors on the device (may run in the loop's prefetch thread;
        only ``rng``'s torch stream is used)."""
        cfg, g = self.cfg, rng.torch
        rows = torch.randint(len(self.data), (self.local_batch,), generator=g)
        extra = torch.randperm(self.steps_per_ep - 1, generator=g)[: cfg.decode_steps - 1] + 1
        decode = torch.cat([extra.sort().values, torch.tensor([self.steps_per_ep])])
        cuda = self.device.type == "cuda"
        fr = self.data.frames_at(rows, torch.cat([torch.zeros(1, dtype=decode.dtype), decode]), self.device, cuda)
        actions = self.data.actions[rows]
        actions = (actions.pin_memory() if cuda else actions).to(self.device, non_blocking=True)
        out = (fr[:, 0], actions, fr[:, 1:], decode.to(self.device))
        if self.latent:  # the posterior's noise, from the same stream (a deterministic model draws none)
            out += (torch.randn(self.local_batch, self.latent, generator=g).to(self.device),)
        if self.walk:  # the measured hand starts (no random numbers drawn)
            out += (self.data.hand[rows].to(self.device),)
        return out

    def train_step(self, net, step: int, rng: StepRNG, fetched=None) -> dict:
        cfg = self.cfg
        first, actions, targets, decode, *rest = fetched if fetched is not None else self.fetch(step, rng)
        eps = rest.pop(0) if self.latent else None
        extra = {"hand_target": rest.pop(0)} if self.walk else {}
        ctx, tgt = to_float_images(first), to_float_images(targets)
        lr = lr_at(cfg, step)
        for grp in self.opt.param_groups:
            grp["lr"] = lr
        with self.amp():
            if self.latent:
                pred, kl, *hand = net(ctx, actions, decode, final=tgt[:, -1], eps=eps, **extra)
                mse, kl = F.mse_loss(pred.float(), tgt), kl.float().mean()
                w = kl_weight_at(cfg, step)
                loss = mse + w * kl
            else:
                pred, *hand = net(ctx, actions, decode, **extra) if self.walk else (net(ctx, actions, decode),)
                loss = mse = F.mse_loss(pred.float(), tgt)
            if self.walk:
                loss = loss + cfg.hand_weight * hand[0].float().mean()
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), cfg.grad_clip)
        self.opt.step()
        out = {"train_mse": mse.item(), "lr": lr}
        if self.latent:
            out.update(train_kl=kl.item(), kl_weight=w)
        if self.walk:
            out["train_hand_pct"] = self.hand_pct(hand[0].detach())
        return out

    def validate(self, split: str) -> dict:
        data = self.held[split]
        if data is None:
            return {}
        with torch.random.fork_rng(devices=[]):  # a stochastic model's prior draws: the same at every validation
            torch.manual_seed(0)
            m = evaluate_horizons(self.model, data, batch_size=32, device=self.device, with_ssim=False)
        self.last_horizons = {"episodes": m["episodes"], "psnr": [round(x, 3) for x in m["psnr"]],
                              "copy_psnr": [round(x, 3) for x in m["copy_psnr"]]}
        out = {"mse": float(np.mean(m["mse"])), "psnr": float(np.mean(m["psnr"])),
               "copy_psnr": float(np.mean(m["copy_psnr"]))}
        if self.walk:
            with torch.no_grad():
                errs = [self.model.hand_error(self.model.encode(data.batch(rows, self.device)[0]),
                                              data.hand[rows].to(self.device))
                        for rows in torch.arange(len(data)).split(32)]
            out["hand_pct"] = self.hand_pct(torch.cat(errs))
        if self.latent:
            p = evaluate_horizons(self.model, data, batch_size=32, device=self.device, with_ssim=False,
                                  posterior=True)
            # the training loss at its full KL weight, z at the posterior mean: what best/ is chosen on
            out.update(post_mse=float(np.mean(p["mse"])), kl=p["kl"],
                       loss=float(np.mean(p["mse"])) + self.cfg.kl_weight * p["kl"])
        return out

    def checkpoint_config(self) -> dict:
        return {"model": self.model.cfg.to_dict(), "horizons": self.last_horizons}

    def extra_state(self) -> dict:
        return {}

    def load_extra_state(self, state: dict) -> None:
        pass


def train(cfg: TrainConfig, resume: bool | None = None) -> dict:
    """Train as ``cfg`` says (``resume`` overrides cfg.resume); returns the summary (see lorel.core.loop)."""
    if resume is not None:
        cfg.resume = resume
    return run_training(cfg, DynamicsFamily)
