"""What LCBC and LCRL share: labelled transitions of a snapshot, the config, the trained-policy base.

Training reads a snapshot's usable labels (lorel.core.labels: "do nothing" rows kept
in simulation, flagged crowd rows dropped by default), takes the episodes of the
shared train / validation / test split (lorel.core.split) and draws (label row,
time step) pairs. Every instruction is encoded once by the frozen text encoder
before training. The loop, checkpoints and resume are lorel.core.loop's.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np
import torch

from ..core.checkpoint import model_version
from ..core.images import to_float_images
from ..core.labels import FILTER_MODES, describe_filter, usable_rows
from ..core.loop import RunConfig
from ..core.split import EpisodeSplit, indices_digest, split_episodes
from ..data.snapshot import Snapshot


class BaselineError(ValueError):
    """Bad input to a baseline (message names the file or setting)."""


@dataclass
class CommonConfig(RunConfig):
    steps: int = 2000
    batch_size: int = 32
    lr: float = 1e-4  # Adam; the paper's reward used 1e-5, far too slow for a few thousand CPU steps
    weight_decay: float = 0.0
    grad_clip: float = 10.0
    filter_do_nothing: str = "auto"  # drop flagged label rows: auto (crowd rows only), on, off
    val_samples: int = 1024  # held-out (label, step) pairs scored at each evaluation
    eval_every: int = 250
    log_every: int = 25
    ckpt_every: int = 250
    device: str = "cpu"
    text_encoder: str | None = None  # model name or folder; None = bundled all-MiniLM-L6-v2
    pooling: str = "mean"
    # model shape (docs/protocol.md: latent 128, FC 512 x 4; head L, L, L)
    latent: int = 128
    fc_width: int = 512
    fc_layers: int = 4
    head_width: int = 128
    head_layers: int = 3
    conv_width: float = 1.0  # channel multiplier of the conv stack (1: the paper's; smaller trains faster)

    CHOICES: ClassVar[dict] = {**RunConfig.CHOICES, "filter_do_nothing": FILTER_MODES, "pooling": ("mean", "cls", "last_token")}

    def check(self) -> None:
        super().check()
        if self.batch_size < 1 or self.lr <= 0:
            raise BaselineError("batch_size must be >= 1 and lr > 0")
        if self.filter_do_nothing not in FILTER_MODES:
            raise BaselineError(f"filter_do_nothing must be one of {FILTER_MODES}, got {self.filter_do_nothing!r}")


class LabelledTransitions:
    """Label rows of a snapshot as arrays, with the frames gathered per batch from the memmap.

    rows: episode index and instruction index per usable label row; texts: the
    unique instructions; text_emb (U, D) their embeddings. ``ep_texts[e]`` is
    the set of instruction indices labelling episode e (for choosing negatives).
    """

    def __init__(self, snap: Snapshot, cfg: CommonConfig, encoder, split: EpisodeSplit | None = None):
        if split is None:  # the training loop passes its split; this is the same one
            split = split_episodes(len(snap), cfg.val_fraction, cfg.test_fraction, cfg.split_seed)
        rows = usable_rows(snap.labels, cfg.filter_do_nothing)
        if not rows:
            how = describe_filter(snap.labels, cfg.filter_do_nothing)
            raise BaselineError(f"{snap.path}: no usable labels to train on ({how}); label episodes first")
        n, self.views, self.frames_per_episode, self.height, self.width, _ = snap.frames.shape
        if self.frames_per_episode < 2:
            raise BaselineError(f"{snap.path}: episodes have {self.frames_per_episode} frame(s); need at least 2")
        if snap.actions.shape[1] != self.frames_per_episode - 1:
            raise BaselineError(f"{snap.path}: {self.frames_per_episode} frames but {snap.actions.shape[1]} "
                                "actions per episode (expected one more frame than actions)")
        if self.height != self.width:
            raise BaselineError(f"{snap.path}: frames are {self.height}x{self.width}; the encoder needs square frames")
        self.snap = snap
        self.frames = snap.frames
        self.actions = snap.actions
        self.action_dim = int(snap.actions.shape[2])
        self.texts = sorted({r["instruction"] for r in rows})
        tindex = {t: i for i, t in enumerate(self.texts)}
        self.row_ep = np.array([r["episode_index"] for r in rows], np.int64)
        self.row_text = np.array([tindex[r["instruction"]] for r in rows], np.int64)
        self.ep_texts: dict[int, set[int]] = {}
        for e, t in zip(self.row_ep, self.row_text):
            self.ep_texts.setdefault(int(e), set()).add(int(t))
        self.split = split
        self.rows = {s: np.flatnonzero(np.isin(self.row_ep, split[s])) for s in ("train", "val", "test")}
        self.train_rows, self.val_rows = self.rows["train"], self.rows["val"]
        self.train_eps = np.unique(self.row_ep[self.train_rows])
        if not len(self.train_rows):
            raise BaselineError(f"{snap.path}: no usable label rows on the {len(split.train)} training episodes")
        self.text_emb = encoder.encode(self.texts).float()

    @property
    def steps_per_episode(self) -> int:
        return self.frames_per_episode - 1

    def gather(self, eps: np.ndarray, t: np.ndarray) -> torch.Tensor:
        """uint8 frames (B, V, H, W, 3) of episodes eps at time steps t."""
        return torch.from_numpy(np.ascontiguousarray(self.frames[eps, :, t]))

    def batch(self, rows: np.ndarray, t: np.ndarray, text_idx: np.ndarray | None = None, *,
              next_frame: bool = False, device="cpu") -> dict:
        """Float images, actions and text embeddings of label rows at steps t (text_idx overrides the label)."""
        eps = self.row_ep[rows]
        text_idx = self.row_text[rows] if text_idx is None else text_idx
        out = {"s0": to_float_images(self.gather(eps, np.zeros_like(t)), device),
               "s": to_float_images(self.gather(eps, t), device),
               "a": torch.from_numpy(np.ascontiguousarray(self.actions[eps, t])).float().to(device),
               "text": self.text_emb[torch.from_numpy(text_idx)].to(device)}
        if next_frame:
            out["s1"] = to_float_images(self.gather(eps, t + 1), device)
        return out

    def describe(self) -> dict:
        return {"label_rows": int(len(self.row_ep)), "unique_instructions": len(self.texts),
                "train_episodes": int(len(self.train_eps)), "train_rows": int(len(self.train_rows)),
                "val_rows": int(len(self.val_rows)), "test_rows": int(len(self.rows["test"])),
                "val_digest": indices_digest(self.split.val)}


def pick_text_negatives(data: LabelledTransitions, rows: np.ndarray, g: torch.Generator,
                        pool: np.ndarray, tries: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """For each row, an instruction of another row of ``pool`` that does not label the row's episode.

    Returns (text indices, ok mask); ok is False where no such instruction was found in ``tries`` draws
    (e.g. every episode has the same label), and the caller must not treat that sample as a negative.
    """
    cand = torch.randint(len(pool), (len(rows), tries), generator=g).numpy()
    texts = data.row_text[pool[cand]]  # (B, tries)
    out = data.row_text[rows].copy()
    ok = np.zeros(len(rows), bool)
    for i, r in enumerate(rows):
        own = data.ep_texts[int(data.row_ep[r])]
        for t in texts[i]:
            if int(t) not in own:
                out[i], ok[i] = t, True
                break
    return out, ok


# ---- the trained policy ----------------------------------------------------------------------------------------

class Policy:
    """A trained baseline: ``encode(instructions) -> (N, D)``, ``act(s0, s, text_emb) -> (B, A)`` in [-1, 1].

    s0 (the trial's first image) and s (the current image) are uint8 (B, V, H, W, 3).
    Always eval mode and no_grad.
    """

    method = ""

    def __init__(self, model: torch.nn.Module, config: dict, path: Path, device="cpu", text_encoder=None):
        self.model = model.eval()
        self.config = config
        self.path = Path(path)
        self.device = torch.device(device)
        self.action_dim = int(config["model"]["action_dim"])
        self.views = int(config["model"]["views"])
        self.image_size = int(config["model"]["image_size"])
        self._text_encoder = text_encoder

    @property
    def version(self) -> str:
        return model_version(self.config)

    @property
    def text_encoder(self):
        if self._text_encoder is None:
            from ..text import load_text_encoder

            te = self.config["text_encoder"]
            enc = load_text_encoder(te.get("name"), te.get("pooling", "mean"))
            if te.get("fingerprint") and enc.describe().get("fingerprint") != te["fingerprint"]:
                raise BaselineError(f"{self.path}: trained with text encoder {te.get('name')!r} fingerprint "
                                    f"{te['fingerprint']}, but the one on this machine is "
                                    f"{enc.describe().get('fingerprint')}")
            self._text_encoder = enc
        return self._text_encoder

    @property
    def text_dim(self) -> int:
        return int(self.config["model"]["text_dim"])

    def encode(self, instructions: list[str]) -> torch.Tensor:
        if isinstance(instructions, str):
            raise TypeError("encode takes a list of strings, not one string")
        return self.text_encoder.encode(list(instructions)).float()

    def _inputs(self, s0, s, text_emb) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        s0, s = np.asarray(s0), np.asarray(s)
        want = (self.views, self.image_size, self.image_size, 3)
        for name, x in (("s0", s0), ("s", s)):
            if x.ndim != 5 or tuple(x.shape[1:]) != want:
                raise BaselineError(f"{name} must be uint8 (B, {', '.join(map(str, want))}), got shape {x.shape}")
            if x.dtype != np.uint8:
                raise BaselineError(f"{name} must be uint8 images, got {x.dtype}")
        if s0.shape[0] != s.shape[0]:
            raise BaselineError(f"s0 and s have different batch sizes ({s0.shape[0]} vs {s.shape[0]})")
        b = s.shape[0]
        t = torch.as_tensor(np.asarray(text_emb.cpu() if torch.is_tensor(text_emb) else text_emb, np.float32))
        if t.ndim == 1:
            t = t.unsqueeze(0)
        if t.ndim != 2 or t.shape[1] != self.text_dim or t.shape[0] not in (1, b):
            raise BaselineError(f"text_emb must be ({b}, {self.text_dim}) or ({self.text_dim},), got {tuple(t.shape)}")
        t = t.expand(b, -1)
        dev = self.device
        return to_float_images(s0, dev), to_float_images(s, dev), t.to(dev)

    def act(self, s0, s, text_emb) -> np.ndarray:
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.path}, {self.version})"

