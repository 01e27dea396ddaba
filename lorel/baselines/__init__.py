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

Train with ``lorel baselines train-lcbc|train-lcrl --snapshot PATH --out DIR --steps N``.
A checkpoint folder holds model.safetensors, config.json (method, model class and
shape, text encoder, snapshot path and content hash, hyperparameters, step,
held-out metrics), train_state.pt (exact resume), metrics.csv and curve.png.
"""

from __future__ import annotations

import os
from pathlib import Path

from .common import BaselineError, Policy, read_config
from .lcbc import LCBCConfig, LCBCPolicy, train_lcbc
from .lcrl import LCRLConfig, LCRLPolicy, train_lcrl

POLICIES = {"lcbc": LCBCPolicy, "lcrl": LCRLPolicy}


def load_policy(checkpoint_dir: str | os.PathLike, device: str = "cpu", text_encoder=None) -> Policy:
    """The trained policy in a checkpoint folder; ``text_encoder`` may pass an already loaded one to share."""
    from .common import load_model

    path = Path(checkpoint_dir)
    cfg = read_config(path)
    method = cfg.get("method")
    if method not in POLICIES:
        raise BaselineError(f"{path}/config.json: unknown baseline method {method!r} (expected lcbc or lcrl)")
    model, cfg = load_model(path, device)
    return POLICIES[method](model, cfg, path, device=device, text_encoder=text_encoder)


__all__ = ["BaselineError", "LCBCConfig", "LCBCPolicy", "LCRLConfig", "LCRLPolicy", "Policy", "load_policy",
           "train_lcbc", "train_lcrl"]
