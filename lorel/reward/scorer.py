"""Batched reward scoring for the planner and the evaluation harness."""

from __future__ import annotations

import os
from typing import Sequence

import numpy as np
import torch

from ..core.images import to_float_images
from ..text import TextEncoder
from .checkpoint import load_checkpoint
from .model import RewardClassifier


def to_model_images(x, views: int, size: int, device, name: str = "images") -> torch.Tensor:
    """uint8 (B, V, H, W, 3) / (B, H, W, 3), or float in [0, 1] (B, V, 3, H, W) / (B, 3, H, W),
    numpy or torch -> float (B, V, 3, H, W) on ``device``."""
    t = torch.from_numpy(np.ascontiguousarray(x)) if isinstance(x, np.ndarray) else x
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name}: expected a numpy array or torch tensor, got {type(x).__name__}")
    if t.dtype == torch.uint8:
        if t.dim() == 4:
            t = t.unsqueeze(1)
        if t.dim() != 5 or t.shape[-1] != 3:
            raise ValueError(f"{name}: uint8 images must be (B, V, H, W, 3), got {tuple(t.shape)}")
        t = to_float_images(t, device)
    elif t.is_floating_point():
        if t.dim() == 4:
            t = t.unsqueeze(1)
        if t.dim() != 5 or t.shape[2] != 3:
            raise ValueError(f"{name}: float images must be (B, V, 3, H, W) in [0, 1], got {tuple(t.shape)}")
        t = t.to(device=device, dtype=torch.float32)
    else:
        raise TypeError(f"{name}: dtype {t.dtype} is neither uint8 nor floating point")
    if t.shape[1] != views or t.shape[3] != size or t.shape[4] != size:
        raise ValueError(f"{name}: model expects {views} view(s) of {size}x{size}, got {t.shape[1]} of "
                         f"{t.shape[3]}x{t.shape[4]}")
    return t


class RewardScorer:
    """R(s0, s, l) in [0, 1] from a trained checkpoint, in eval mode.

    * ``encode(instructions)`` -> (N, D) embeddings on the scorer's device (frozen encoder with its cache,
      or the checkpoint's own scratch encoder for "-PM" models).
    * ``score(s0, s, text_emb)`` -> (B,) rewards on the scorer's device. s0 and s are images in either layout of
      :func:`to_model_images`; s0 with B=1 is broadcast to the batch of s (one start frame, many predictions);
      text_emb is (B, D), (1, D) or (D,).
    """

    def __init__(self, model: RewardClassifier, config: dict, device="cpu", text_encoder: TextEncoder | None = None,
                 chunk: int = 1024, cache_dir: str | os.PathLike | None = None):
        self.model = model.to(device).eval()
        self.config = config
        self.device = torch.device(device)
        self.views = model.views
        self.image_size = model.image_size
        self.chunk = chunk
        te = config["text_encoder"]
        self.text_kind = te["kind"]
        if self.text_kind == "pretrained" and text_encoder is None:
            text_encoder = TextEncoder(te["name"], te.get("pooling", "mean"), cache_dir=cache_dir)
            if text_encoder.dim != te["dim"]:
                raise ValueError(f"text encoder {te['name']!r} gives {text_encoder.dim}-d embeddings, the checkpoint "
                                 f"was trained with {te['dim']}-d")
        self.text_encoder = text_encoder
        self.dim = te["dim"]

    @torch.no_grad()
    def encode(self, instructions: Sequence[str]) -> torch.Tensor:
        if isinstance(instructions, str):
            instructions = [instructions]
        if self.text_kind == "scratch":
            return self.model.text.encode(list(instructions)).to(self.device)
        return self.text_encoder.encode(list(instructions)).to(self.device)

    @torch.no_grad()
    def logits(self, s0, s, text_emb) -> torch.Tensor:
        s = to_model_images(s, self.views, self.image_size, self.device, "s")
        s0 = to_model_images(s0, self.views, self.image_size, self.device, "s0")
        b = s.shape[0]
        if s0.shape[0] == 1 and b > 1:
            s0 = s0.expand(b, *s0.shape[1:])
        if s0.shape[0] != b:
            raise ValueError(f"s0 has batch {s0.shape[0]}, s has {b} (s0 may also have batch 1)")
        e = torch.as_tensor(text_emb, dtype=torch.float32, device=self.device)
        if e.dim() == 1:
            e = e.unsqueeze(0)
        if e.dim() != 2 or e.shape[1] != self.dim:
            raise ValueError(f"text_emb must be (B, {self.dim}) or ({self.dim},), got {tuple(e.shape)}")
        if e.shape[0] == 1 and b > 1:
            e = e.expand(b, -1)
        if e.shape[0] != b:
            raise ValueError(f"text_emb has batch {e.shape[0]}, images have {b}")
        self.model.eval()
        return torch.cat([self.model(s0[i:i + self.chunk], s[i:i + self.chunk], e[i:i + self.chunk])
                          for i in range(0, b, self.chunk)]) if b else torch.zeros(0, device=self.device)

    def score(self, s0, s, text_emb) -> torch.Tensor:
        return torch.sigmoid(self.logits(s0, s, text_emb))

    def __call__(self, s0, s, text_emb) -> torch.Tensor:
        return self.score(s0, s, text_emb)


def load_reward(checkpoint_dir: str | os.PathLike, device="cpu", which: str = "best",
                cache_dir: str | os.PathLike | None = None) -> RewardScorer:
    """A run folder (uses ``which``: best/last) or a checkpoint folder -> RewardScorer."""
    model, config, _ = load_checkpoint(checkpoint_dir, which, device="cpu")
    return RewardScorer(model, config, device=device, cache_dir=cache_dir)
