"""Learned baselines of the paper: LCBC (language-conditioned behaviour cloning) and LCRL (offline
language-conditioned Q-learning). Both see what LOReL's reward sees (s0 || s through the same conv
stack, the same frozen sentence encoder) and act directly instead of planning.

Interface for the evaluation harness::

    policy = load_policy(checkpoint_dir, device="cpu")   # config.json says LCBC or LCRL
    emb = policy.encode(["open drawer"])                 # (N, D) float32 tensor, frozen text encoder
    a = policy.act(s0, s, emb)                           # (B, 5) float32 numpy in [-1, 1]

s0 is the trial's first image and s the current one, uint8 (B, V, H, W, 3);
text_emb is (B, D), (1, D) or (D,). act() is batched, no_grad and eval mode, and
deterministic: LCBC is one forward pass; LCRL returns the argmax of Q(s0, s, l, a)
over 256 seeded uniform action samples plus one CEM-style refit on the top 10%.

Train with ``lorel baselines train-lcbc|train-lcrl --snapshot PATH --out RUN --steps N``.
A run folder is lorel.core.checkpoint's: best/ (lowest validation loss) and last/ (with
train_state.pt for exact resume), each with model.safetensors and config.json (method,
model class and shape, text encoder, snapshot path and content hash, hyperparameters,
step, split, held-out metrics); metrics.csv, learning_curve.png and summary.json beside them.
"""

from __future__ import annotations

import os

from ..core.checkpoint import find_checkpoint, load_model, read_config
from .common import BaselineError, Policy
from .lcbc import LCBCConfig, LCBCPolicy, train_lcbc
from .lcrl import LCRLConfig, LCRLPolicy, train_lcrl
from .nets import MODEL_CLASSES

POLICIES = {"lcbc": LCBCPolicy, "lcrl": LCRLPolicy}


def _build(config: dict):
    if config.get("model_class") not in MODEL_CLASSES:
        raise BaselineError(f"unknown baseline model class {config.get('model_class')!r}")
    return MODEL_CLASSES[config["model_class"]](**config["model"])


def load_policy(checkpoint_dir: str | os.PathLike, device: str = "cpu", text_encoder=None,
                which: str = "best") -> Policy:
    """The trained policy of a run folder (its ``which``: best/last) or a checkpoint folder; ``text_encoder``
    may pass an already loaded one to share."""
    folder = find_checkpoint(checkpoint_dir, which)
    method = read_config(folder).get("method")
    if method not in POLICIES:
        raise BaselineError(f"{folder}/config.json: unknown baseline method {method!r} (expected lcbc or lcrl)")
    model, cfg, folder = load_model(folder, _build, family=method, device=device)
    return POLICIES[method](model, cfg, folder, device=device, text_encoder=text_encoder)


__all__ = ["BaselineError", "LCBCConfig", "LCBCPolicy", "LCRLConfig", "LCRLPolicy", "Policy", "load_policy",
           "train_lcbc", "train_lcrl"]
