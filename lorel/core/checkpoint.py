"""One checkpoint format for every model family (reward, dynamics, lcbc, lcrl).

A run folder::

    RUN/best/    config.json + model.safetensors                 (the checkpoint validation picked)
    RUN/last/    config.json + model.safetensors + train_state.pt  (the latest one; exact resume)
    RUN/metrics.csv, RUN/learning_curve.png, RUN/summary.json

config.json holds ``format`` (FORMAT), ``family``, ``model_class``, ``model``
(the constructor arguments), ``step``, ``snapshot`` ({path, content_hash}),
``split`` and whatever the family adds. Each checkpoint folder is written beside
its destination and swapped in whole (lorel.core.atomic.atomic_dir), so a reader
never sees half of one; the step is also in the weights' metadata and checked.

Older layouts (one format per family, before this module) load through
``LEGACY``: the reward's ``lorel-reward/1`` run folders with the weight keys
renamed by ``REWARD_V1_KEYS`` (its conv stack moved into lorel.core.nets.ConvEncoder),
and the flat dynamics / baseline folders ``lorel-dynamics/1`` / ``lorel-baseline/1``
whose keys did not change. They load for inference; resuming one is refused
(its train_state.pt has another layout). Anything else is refused with a message
naming the file.
"""

from __future__ import annotations

import io
import json
import os
from pathlib import Path
from typing import Callable

import torch
from safetensors.torch import load_file, safe_open
from safetensors.torch import save as safetensors_save

from .atomic import atomic_dir, recover_dir

FORMAT = "lorel-checkpoint/2"
WEIGHTS, CONFIG, TRAIN_STATE = "model.safetensors", "config.json", "train_state.pt"
FAMILIES = ("reward", "dynamics", "lcbc", "lcrl")

# Old weight-key prefix -> new prefix (first match wins).
REWARD_V1_KEYS = (("conv.", "encoder.conv."), ("image_fc.", "encoder.fc."))


class CheckpointError(ValueError):
    """A checkpoint that cannot be read, resumed or used (the message names the file)."""


def _snapshot_record(cfg: dict) -> dict:
    snap = cfg.get("snapshot")
    if isinstance(snap, dict):
        return snap
    return {"path": snap, "content_hash": cfg.get("snapshot_hash", "")}


def trained_scene(cfg: dict) -> str | list | None:
    """The mug-slide scene variant a checkpoint's training snapshot was collected in, as its config records it
    (a list for a snapshot of mixed variants; None where unrecorded: older checkpoints, robot data)."""
    snap = cfg.get("snapshot")
    return snap.get("mug_slides") if isinstance(snap, dict) else None


def _migrate_reward_v1(cfg: dict) -> dict:
    split = cfg.get("split", {})
    # v1 selected checkpoints on its one held-out set: that set is this layout's validation split.
    return {**cfg, "family": "reward", "train": cfg.get("hyperparameters", {}),
            "split": {"seed": split.get("seed", 0), "val_episodes": split.get("test_episodes", []),
                      "test_episodes": [], "test_fraction": 0.0}}


def _migrate_flat(family_of: Callable[[dict], str]) -> Callable[[dict], dict]:
    def migrate(cfg: dict) -> dict:
        split = cfg.get("split", {})
        return {**cfg, "family": family_of(cfg), "snapshot": _snapshot_record(cfg),
                "split": {"seed": split.get("split_seed", 0), "val_fraction": split.get("val_fraction", 0.1),
                          "test_fraction": 0.0}}
    return migrate


# format -> (config migration, weight key map)
LEGACY: dict[str, tuple[Callable[[dict], dict], tuple]] = {
    "lorel-reward/1": (_migrate_reward_v1, REWARD_V1_KEYS),
    "lorel-dynamics/1": (_migrate_flat(lambda c: "dynamics"), ()),
    "lorel-baseline/1": (_migrate_flat(lambda c: str(c.get("method", ""))), ()),
}


def canonical_json(obj) -> bytes:
    """Compact JSON with sorted keys: one byte string for equal content, whatever the dicts' order."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()


def read_safetensors_header(f) -> dict | None:
    """The JSON header of the safetensors file open in ``f``, leaving ``f`` at the start of the tensor data; None
    (``f`` back at its start) for a file too short or whose header is not a JSON object."""
    head = f.read(8)
    n = int.from_bytes(head, "little") if len(head) == 8 else -1
    raw = f.read(n) if 0 < n <= 100_000_000 else b""
    try:
        header = json.loads(raw)
    except (UnicodeDecodeError, ValueError):
        header = None
    if not isinstance(header, dict):
        f.seek(0)
        return None
    return header


def save_safetensors(tensors: dict[str, torch.Tensor], path: str | os.PathLike, metadata: dict[str, str]) -> Path:
    """Write ``tensors`` as a safetensors file whose bytes depend only on the tensors and ``metadata``.

    safetensors' own writer lists the metadata map in an order that changes from one save to the next, so a
    model saved twice made two files; here its header is rewritten with sorted keys (padded to 8 bytes as the
    format asks), the tensor data left as written. Any safetensors reader loads it."""
    buf = io.BytesIO(safetensors_save(tensors, metadata=metadata))
    text = canonical_json(read_safetensors_header(buf))
    text += b" " * (-len(text) % 8)
    path = Path(path)
    with open(path, "wb") as f:
        f.write(len(text).to_bytes(8, "little"))
        f.write(text)
        f.write(buf.getbuffer()[buf.tell():])
    return path


def save_checkpoint(folder: str | os.PathLike, model: torch.nn.Module, config: dict,
                    train_state: dict | None = None) -> Path:
    """Write one checkpoint folder atomically. ``config`` must hold family and step; model_class and
    model (``model.hparams``) are filled in."""
    folder = Path(folder)
    family, step = config.get("family"), int(config["step"])
    if family not in FAMILIES:
        raise CheckpointError(f"{folder}: unknown family {family!r} (one of {', '.join(FAMILIES)})")
    full = {"format": FORMAT, "family": family, "model_class": type(model).__name__,
            "model": getattr(model, "hparams", {}), **config}
    with atomic_dir(folder) as tmp:
        weights = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
        save_safetensors(weights, tmp / WEIGHTS, {"format": FORMAT, "family": family, "step": str(step)})
        if train_state is not None:
            torch.save({**train_state, "step": step}, tmp / TRAIN_STATE)
        (tmp / CONFIG).write_text(json.dumps(full, indent=2, default=str))
    return folder


def find_checkpoint(path: str | os.PathLike, which: str = "best") -> Path:
    """A checkpoint folder itself, or a run folder holding best/ and last/ (or what a crash mid-swap left)."""
    path = Path(path)
    if (path / CONFIG).is_file():
        return path
    cand = recover_dir(path / which)
    if cand is not None and (cand / CONFIG).is_file():
        return cand
    if not path.exists():
        raise CheckpointError(f"{path}: no such checkpoint folder")
    raise CheckpointError(f"{path}: not a checkpoint (no {CONFIG} here or in {which}/)")


def has_checkpoint(run: str | os.PathLike, which: str = "last") -> bool:
    try:
        find_checkpoint(Path(run) / which)
        return True
    except CheckpointError:
        return False


def read_config(folder: str | os.PathLike, family: str | tuple[str, ...] | None = None) -> dict:
    """config.json in the current layout (an older one migrated; ``migrated_from`` then names it)."""
    f = Path(folder) / CONFIG
    if not f.is_file():
        raise CheckpointError(f"{folder}: not a checkpoint (no {CONFIG})")
    try:
        cfg = json.loads(f.read_text())
    except (OSError, ValueError) as exc:
        raise CheckpointError(f"{f}: unreadable ({exc})") from exc
    if not isinstance(cfg, dict):
        raise CheckpointError(f"{f}: not a JSON object")
    fmt = cfg.get("format")
    if fmt in LEGACY:
        cfg = {**LEGACY[fmt][0](cfg), "migrated_from": fmt}
    elif fmt != FORMAT:
        raise CheckpointError(f"{f}: unknown checkpoint format {fmt!r} (this version reads {FORMAT!r} and "
                              f"{', '.join(map(repr, LEGACY))})")
    if "step" not in cfg or "model_class" not in cfg:
        raise CheckpointError(f"{f}: incomplete (no step or model_class)")
    wanted = (family,) if isinstance(family, str) else family
    if wanted and cfg.get("family") not in wanted:
        raise CheckpointError(f"{f}: a {cfg.get('family')!r} checkpoint, not {' or '.join(wanted)}")
    return cfg


def read_weights(folder: str | os.PathLike, config: dict) -> dict[str, torch.Tensor]:
    """The state dict on the CPU, keys mapped to the current names for an older format."""
    wf = Path(folder) / WEIGHTS
    if not wf.is_file():
        raise CheckpointError(f"{folder}: missing {WEIGHTS}")
    try:
        with safe_open(str(wf), "pt") as f:
            meta = f.metadata() or {}
        state = load_file(str(wf), device="cpu")
    except Exception as exc:  # safetensors raises its own error types
        raise CheckpointError(f"{wf}: unreadable weights ({exc})") from exc
    if "step" in meta and meta["step"] != str(config["step"]):
        raise CheckpointError(f"{folder}: weights are from step {meta['step']} but {CONFIG} says {config['step']} "
                              "(incomplete checkpoint write, or files of two checkpoints mixed?)")
    keymap = LEGACY[config["migrated_from"]][1] if config.get("migrated_from") else ()
    if keymap:
        state = {_map_key(k, keymap): v for k, v in state.items()}
    return state


def _map_key(key: str, keymap) -> str:
    for old, new in keymap:
        if key.startswith(old):
            return new + key[len(old):]
    return key


def load_model(path: str | os.PathLike, build: Callable[[dict], torch.nn.Module], *, which: str = "best",
               family: str | tuple[str, ...] | None = None, device: str | torch.device = "cpu"
               ) -> tuple[torch.nn.Module, dict, Path]:
    """(model in eval mode on ``device``, config, checkpoint folder); ``build(config)`` makes the empty model."""
    folder = find_checkpoint(path, which)
    config = read_config(folder, family)
    try:
        model = build(config)
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{folder / CONFIG}: cannot build {config.get('model_class')!r} from it ({exc})") \
            from exc
    try:
        model.load_state_dict(read_weights(folder, config))
    except RuntimeError as exc:
        raise CheckpointError(f"{folder / WEIGHTS}: weights do not fit the model in {CONFIG} ({exc})") from exc
    return model.to(device).eval(), config, folder


def load_train_state(folder: str | os.PathLike) -> dict:
    folder = Path(folder)
    f = folder / TRAIN_STATE
    if not f.is_file():
        raise CheckpointError(f"{folder}: no {TRAIN_STATE}; only a 'last' checkpoint can be resumed")
    cfg = read_config(folder)
    if cfg.get("migrated_from"):
        raise CheckpointError(f"{f}: written by {cfg['migrated_from']}, whose training state this version cannot "
                              "continue; the weights still load for use, but start a new run to train further")
    try:
        return torch.load(f, map_location="cpu", weights_only=True)
    except Exception as exc:  # a torn or foreign pickle
        raise CheckpointError(f"{f}: unreadable ({exc})") from exc


def model_version(config: dict) -> str:
    """The version string planners and evaluations record: NAME@stepN/snapshot:HASH12 (NAME is the baseline
    method or the model class)."""
    name = config.get("method") or config.get("model_class", "model")
    h = str(_snapshot_record(config).get("content_hash") or "")[:12]
    return f"{name}@step{config.get('step', '?')}" + (f"/snapshot:{h}" if h else "")
