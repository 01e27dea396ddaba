"""Loading a dynamics checkpoint (the format is lorel.core.checkpoint's, shared by every family)."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import torch

from ..core.checkpoint import CheckpointError, load_model, model_version, read_config
from .model import MODEL_CLASSES, DynamicsConfig, LatentRecurrentPredictor

HINT = "train one with `lorel dynamics train --snapshot SNAPSHOT --out DIR`"


def build_model(config: dict) -> LatentRecurrentPredictor:
    if config.get("model_class") not in MODEL_CLASSES:
        raise CheckpointError(f"unknown dynamics model class {config.get('model_class')!r}")
    return MODEL_CLASSES[config["model_class"]](DynamicsConfig.from_dict(config["model"]))


@dataclass
class LoadedDynamics:
    model: LatentRecurrentPredictor
    config: dict
    path: Path

    @property
    def version(self) -> str:
        return model_version(self.config)


def load_dynamics(path: str | os.PathLike, device: str | torch.device = "cpu", which: str = "best"
                  ) -> LoadedDynamics:
    """A run folder (its ``which``: best/last) or a checkpoint folder -> the model in eval mode, with its config."""
    try:
        model, config, folder = load_model(path, build_model, which=which, family="dynamics", device=device)
    except CheckpointError as exc:
        if "not a checkpoint" in str(exc) or "no such" in str(exc):
            raise CheckpointError(f"{exc}: not a dynamics checkpoint; {HINT}") from exc
        raise
    return LoadedDynamics(model, config, folder)


__all__ = ["CheckpointError", "LoadedDynamics", "build_model", "load_dynamics", "read_config"]
