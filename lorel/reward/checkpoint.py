"""Reward checkpoints: a folder with ``model.safetensors`` + ``config.json`` (+ ``train_state.pt``).

config.json names the model class and its shape, the text encoder, the
snapshot (path and content hash), the hyperparameters, step and metrics, and
the held-out episodes, so a checkpoint is enough to rebuild and evaluate the
model. train_state.pt (only in "last") holds what exact resume needs:
optimizer state, every rank's RNG states, step, metric accumulators.

A folder is written beside its destination and swapped in, so a reader
never sees half a checkpoint.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from ..text import ScratchTextEncoder
from .model import RewardClassifier

FORMAT = "lorel-reward/1"
WEIGHTS, CONFIG, TRAIN_STATE = "model.safetensors", "config.json", "train_state.pt"


class CheckpointError(ValueError):
    pass


def build_model(config: dict) -> RewardClassifier:
    if config.get("model_class") != "RewardClassifier":
        raise CheckpointError(f"unknown model class {config.get('model_class')!r}")
    te = config["text_encoder"]
    text = None
    if te["kind"] == "scratch":
        text = ScratchTextEncoder(te["vocab"], dim=te["dim"], word_dim=te["word_dim"])
    return RewardClassifier(**config["model"], text_encoder=text)


def save_checkpoint(folder: str | os.PathLike, model: RewardClassifier, config: dict,
                    train_state: dict | None = None) -> Path:
    folder = Path(folder)
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = folder.with_name(f".{folder.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
        save_file(state, tmp / WEIGHTS, metadata={"format": FORMAT})
        (tmp / CONFIG).write_text(json.dumps({"format": FORMAT, "model_class": type(model).__name__, **config},
                                             indent=2, default=str))
        if train_state is not None:
            torch.save(train_state, tmp / TRAIN_STATE)
        old = folder.with_name(f".{folder.name}.old-{os.getpid()}")
        if folder.exists():
            os.replace(folder, old)
        os.replace(tmp, folder)
        shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return folder


def find_checkpoint(path: str | os.PathLike, which: str = "best") -> Path:
    """A checkpoint folder itself, or a run folder holding best/ and last/."""
    path = Path(path)
    if (path / CONFIG).is_file():
        return path
    cand = path / which
    if (cand / CONFIG).is_file():
        return cand
    # A crash between the two renames of save_checkpoint leaves only the previous copy.
    olds = sorted(path.glob(f".{which}.old-*"))
    if olds and (olds[-1] / CONFIG).is_file():
        return olds[-1]
    if not path.exists():
        raise CheckpointError(f"{path}: no such checkpoint folder")
    raise CheckpointError(f"{path}: not a reward checkpoint (no {CONFIG} here or in {which}/)")


def read_config(folder: str | os.PathLike) -> dict:
    f = Path(folder) / CONFIG
    try:
        cfg = json.loads(f.read_text())
    except (OSError, ValueError) as exc:
        raise CheckpointError(f"{f}: unreadable ({exc})") from exc
    if cfg.get("format") != FORMAT:
        raise CheckpointError(f"{f}: unknown format {cfg.get('format')!r}")
    return cfg


def load_checkpoint(path: str | os.PathLike, which: str = "best", device: str | torch.device = "cpu"
                    ) -> tuple[RewardClassifier, dict, Path]:
    folder = find_checkpoint(path, which)
    config = read_config(folder)
    model = build_model(config)
    try:
        state = load_file(folder / WEIGHTS, device="cpu")
    except (OSError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"{folder / WEIGHTS}: unreadable weights ({exc})") from exc
    try:
        model.load_state_dict(state)
    except RuntimeError as exc:
        raise CheckpointError(f"{folder / WEIGHTS}: weights do not fit the model in {CONFIG} ({exc})") from exc
    return model.to(device), config, folder


def load_train_state(folder: str | os.PathLike) -> dict:
    f = Path(folder) / TRAIN_STATE
    if not f.is_file():
        raise CheckpointError(f"{folder}: no {TRAIN_STATE}; only a 'last' checkpoint can be resumed")
    return torch.load(f, map_location="cpu", weights_only=True)
