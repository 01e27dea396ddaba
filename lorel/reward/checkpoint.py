"""Reward checkpoints: lorel.core.checkpoint's format (run folder with best/ and last/), the reward's model.

config.json also names the text encoder (kind, name, dim and fingerprint, or the
scratch encoder's vocabulary), so a checkpoint is enough to rebuild and score.
Older ``lorel-reward/1`` checkpoints load through the core's key map.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

from ..core.checkpoint import (CheckpointError, find_checkpoint, load_model, load_train_state, read_config,
                               save_checkpoint)
from ..text import ScratchTextEncoder
from .model import RewardClassifier


def build_model(config: dict) -> RewardClassifier:
    if config.get("model_class") != "RewardClassifier":
        raise CheckpointError(f"unknown model class {config.get('model_class')!r}")
    te = config["text_encoder"]
    text = None
    if te["kind"] == "scratch":
        text = ScratchTextEncoder(te["vocab"], dim=te["dim"], word_dim=te["word_dim"])
    return RewardClassifier(**config["model"], text_encoder=text)


def load_checkpoint(path: str | os.PathLike, which: str = "best", device: str | torch.device = "cpu"
                    ) -> tuple[RewardClassifier, dict, Path]:
    """A run folder (its ``which``: best/last) or a checkpoint folder -> (model in eval mode, config, folder)."""
    return load_model(path, build_model, which=which, family="reward", device=device)


__all__ = ["CheckpointError", "build_model", "find_checkpoint", "load_checkpoint", "load_train_state",
           "read_config", "save_checkpoint"]
