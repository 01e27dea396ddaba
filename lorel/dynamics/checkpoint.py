"""Dynamics checkpoints: model.safetensors + config.json (+ train_state.pt to resume).

config.json names the model class, its settings, the snapshot (path and content
hash) it was trained on, the split, the training settings and the step. Files
are written under temporary names and renamed into place; the step is stored in
both the weights' metadata and the config so a half-written checkpoint is
detected instead of silently mixing two steps.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import torch
from safetensors.torch import load_file, safe_open, save_file

from .model import MODEL_CLASSES, DynamicsConfig, LatentRecurrentPredictor

FORMAT = "lorel-dynamics/1"
WEIGHTS = "model.safetensors"
CONFIG = "config.json"
TRAIN_STATE = "train_state.pt"


class CheckpointError(ValueError):
    pass


def _atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def save_checkpoint(out: str | os.PathLike, model: LatentRecurrentPredictor, config: dict,
                    train_state: dict | None = None) -> Path:
    """config: everything but the model settings (training, snapshot, step); step is required."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    step = int(config["step"])
    full = {"format": FORMAT, "model_class": type(model).__name__, "model": model.cfg.to_dict(), **config}
    if train_state is not None:
        tmp = out / f".{TRAIN_STATE}.tmp-{os.getpid()}"
        torch.save({**train_state, "step": step}, tmp)
        os.replace(tmp, out / TRAIN_STATE)
    tmp = out / f".{WEIGHTS}.tmp-{os.getpid()}"
    weights = {k: v.detach().to("cpu").contiguous() for k, v in model.state_dict().items()}
    save_file(weights, str(tmp), metadata={"step": str(step), "format": FORMAT})
    os.replace(tmp, out / WEIGHTS)
    _atomic_write_text(out / CONFIG, json.dumps(full, indent=2))
    return out


def read_config(path: str | os.PathLike) -> dict:
    path = Path(path)
    cf = path / CONFIG
    if not cf.is_file():
        raise CheckpointError(f"{path}: not a dynamics checkpoint (no {CONFIG}); train one with "
                              "`lorel dynamics train --snapshot SNAPSHOT --out DIR`")
    try:
        cfg = json.loads(cf.read_text())
    except ValueError as exc:
        raise CheckpointError(f"{cf}: unreadable ({exc})") from exc
    if cfg.get("format") != FORMAT:
        raise CheckpointError(f"{cf}: format {cfg.get('format')!r} is not {FORMAT!r}")
    if cfg.get("model_class") not in MODEL_CLASSES:
        raise CheckpointError(f"{cf}: unknown model class {cfg.get('model_class')!r}")
    return cfg


@dataclass
class LoadedDynamics:
    model: LatentRecurrentPredictor
    config: dict
    path: Path

    @property
    def version(self) -> str:
        snap = str(self.config.get("snapshot_hash", ""))[:12]
        return f"{self.config['model_class']}@step{self.config['step']}/snapshot:{snap}"


def load_dynamics(path: str | os.PathLike, device: str | torch.device = "cpu") -> LoadedDynamics:
    """The model in eval mode with its config; errors name the folder and the problem."""
    path = Path(path)
    cfg = read_config(path)
    wf = path / WEIGHTS
    if not wf.is_file():
        raise CheckpointError(f"{path}: missing {WEIGHTS}")
    try:
        with safe_open(str(wf), "pt") as f:
            meta = f.metadata() or {}
        state = load_file(str(wf), device="cpu")
    except Exception as exc:  # safetensors raises its own error types
        raise CheckpointError(f"{wf}: unreadable weights ({exc})") from exc
    if meta.get("step") != str(cfg["step"]):
        raise CheckpointError(f"{path}: weights are from step {meta.get('step')} but {CONFIG} says "
                              f"{cfg['step']} (incomplete checkpoint write?)")
    model = MODEL_CLASSES[cfg["model_class"]](DynamicsConfig.from_dict(cfg["model"]))
    try:
        model.load_state_dict(state)
    except RuntimeError as exc:
        raise CheckpointError(f"{wf}: weights do not fit the model in {CONFIG} ({exc})") from exc
    model.to(device).eval()
    return LoadedDynamics(model, cfg, path)


def load_train_state(path: str | os.PathLike) -> dict | None:
    f = Path(path) / TRAIN_STATE
    if not f.is_file():
        return None
    return torch.load(f, map_location="cpu", weights_only=True)
