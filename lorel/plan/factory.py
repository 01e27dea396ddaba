"""Rollout models and costs built from checkpoint paths, each with a version.

Every caller that plans (``lorel plan``, the plan service, the evaluation) builds
its parts here, so a model is loaded, prepared and named the same way
everywhere. A version names where a model came from (class, step, snapshot)
and the content hash of its files, so two checkpoints share a name only when
their weights and model settings are the same to the bit (a training repeated
exactly, in another folder or at another speed, is the same model).
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

import torch

from ..core.checkpoint import canonical_json, read_safetensors_header
from .costs import Cost, EnsembleRewardCost, LorelRewardCost, OracleCost
from .models import LearnedDynamics, SimulatorModel

MODEL_KINDS = ("learned", "simulator")
COST_KINDS = ("lorel", "oracle", "pixel", "lpips")
# Optimiser and sampler state say how training would go on, not what the model computes.
_NOT_CONTENT = {"train_state.pt"}


def checkpoint_folder(path: str | os.PathLike) -> Path:
    """The folder a loader reads: a run folder's best/ checkpoint, or the folder itself."""
    path = Path(path)
    if (path / "best").is_dir():
        return path / "best"
    return path


# What config.json records about the run rather than the model: where it ran, from which folder, how long it took
# and how it was driven. A training repeated exactly writes the same weights with other values here.
_RUN_RECORD = {"elapsed_s", "device", "world_size"}
_RUN_RECORD_TRAIN = {"out", "snapshot", "threads", "device", "resume", "progress", "max_minutes", "stop_after"}


def _model_config_bytes(raw: bytes) -> bytes:
    """config.json without its run record (the snapshot's content hash stays, its path goes), canonically
    serialised; a file that is not a JSON object is hashed as it is."""
    try:
        cfg = json.loads(raw)
    except (UnicodeDecodeError, ValueError):
        return raw
    if not isinstance(cfg, dict):
        return raw
    cfg = {k: v for k, v in cfg.items() if k not in _RUN_RECORD}
    if isinstance(cfg.get("train"), dict):
        cfg["train"] = {k: v for k, v in cfg["train"].items() if k not in _RUN_RECORD_TRAIN}
    if isinstance(cfg.get("snapshot"), dict):
        cfg["snapshot"] = {k: v for k, v in cfg["snapshot"].items() if k != "path"}
    return canonical_json(cfg)


def checkpoint_hash(path: str | os.PathLike) -> str:
    """sha256 over the files that make a checkpoint's model: its weights (a safetensors header with sorted keys)
    and config.json less the run record (_RUN_RECORD: the run's folder, wall time, threads...), or every file but
    the training state when it holds no safetensors weights (e.g. LPIPS .pth files)."""
    folder = checkpoint_folder(path)
    if not folder.exists():
        raise FileNotFoundError(f"{path}: no such checkpoint")
    if folder.is_file():
        files = [folder]
    else:
        files = sorted(p for p in folder.iterdir() if p.is_file())
        weights = [p for p in files if p.suffix == ".safetensors"]
        if weights:
            files = sorted(weights + [p for p in files if p.name == "config.json"])
        else:
            files = [p for p in files if p.name not in _NOT_CONTENT and not p.name.startswith(".")]
    if not files:
        raise FileNotFoundError(f"{path}: no model files to hash")
    h = hashlib.sha256()
    for p in files:
        h.update(p.name.encode() + b"\0")
        if p.name == "config.json":
            h.update(_model_config_bytes(p.read_bytes()))
        else:
            with open(p, "rb") as f:
                # safetensors' own writer orders its metadata map differently from one save to the next (three
                # 4-step trainings from one seed: equal tensors, two different files each for best/ and last/), so
                # the header is hashed with sorted keys, then the data (lorel.core.checkpoint.save_safetensors
                # writes it so; older files and other tools' may not); a header that does not parse is hashed as is
                header = read_safetensors_header(f) if p.suffix == ".safetensors" else None
                if header is not None:
                    h.update(b"safetensors-header:" + canonical_json(header) + b"\0")
                for block in iter(lambda: f.read(1 << 20), b""):
                    h.update(block)
        h.update(b"\0")
    return h.hexdigest()


@dataclass
class LoadedReward:
    """A reward scorer ready for planning, with the version its plans report."""

    scorer: object  # lorel.reward.RewardScorer
    version: str
    content_hash: str


def reward_version(config: dict, content_hash: str = "") -> str:
    """The checkpoint's model version (one definition: lorel.core.checkpoint) plus its content hash."""
    from ..core.checkpoint import model_version

    return model_version(config) + (f"/sha:{content_hash[:12]}" if content_hash else "")


def load_reward_for_planning(path: str | os.PathLike, device="cpu", cache_dir=None,
                             compile: bool = False) -> LoadedReward:
    """The LOReL reward as planners use it. The scorer is owned here, so its memory layout is set
    here, once: channels-last gives the same numbers and about twice the speed for the classifier's
    convs on CPU (oneDNN). ``compile`` runs the classifier through torch.compile with its weights frozen
    (fused conv + ReLU; tens of seconds of compiling per batch size and precision, see LearnedDynamics)."""
    from ..reward import load_reward

    scorer = load_reward(path, device=device, cache_dir=cache_dir)
    if scorer.device.type == "cpu":
        scorer.model.to(memory_format=torch.channels_last)
    if compile:
        scorer.model = torch.compile(scorer.model, options={"freezing": True})
    digest = checkpoint_hash(path)
    return LoadedReward(scorer, reward_version(scorer.config, digest), digest)


def build_model(kind: str, dynamics: str | os.PathLike | None = None, device="cpu", image_size: int = 64,
                cameras=("lorel_front",), compile: bool = False, mug_slides: str | None = None):
    """'learned' (a dynamics checkpoint) or 'simulator' (the true simulator, for diagnostics; ``mug_slides``: its
    scene variant, default the scene's default)."""
    if kind == "learned":
        if not dynamics:
            raise ValueError("the learned-dynamics planner needs a dynamics checkpoint")
        return LearnedDynamics.from_checkpoint(dynamics, device, compile=compile)
    if kind == "simulator":
        return SimulatorModel(image_size=image_size, cameras=cameras, mug_slides=mug_slides)
    raise ValueError(f"unknown rollout model {kind!r}; choose from {list(MODEL_KINDS)}")


def build_cost(kind: str, *, task=None, instruction: str | None = None,
               reward: LoadedReward | list[LoadedReward] | None = None, goal_images=None, lpips=None) -> Cost:
    """One cost for one trial or request: 'lorel' needs the reward (or a list: their mean probability,
    EnsembleRewardCost) and the instruction, 'oracle' the
    task, 'pixel' and 'lpips' the goal images (and 'lpips' the loaded network)."""
    if kind == "lorel":
        if reward is None or (isinstance(reward, (list, tuple)) and not reward):
            raise ValueError("the LOReL cost needs a reward checkpoint")
        if isinstance(reward, (list, tuple)):  # several rewards: the mean of their probabilities
            members = [LorelRewardCost(r.scorer, instruction or "", r.version) for r in reward]
            return members[0] if len(members) == 1 else EnsembleRewardCost(members)
        return LorelRewardCost(reward.scorer, instruction or "", reward.version)
    if kind == "oracle":
        if task is None:
            raise ValueError("the oracle cost needs the task")
        return OracleCost(task)
    if kind in ("pixel", "lpips"):
        from .goal_image import LpipsGoalCost, PixelGoalCost

        if goal_images is None:
            raise ValueError(f"the {kind} cost needs a goal image")
        if kind == "pixel":
            return PixelGoalCost(goal_images)
        if lpips is None:
            raise ValueError("the LPIPS cost needs its network (load_lpips)")
        return LpipsGoalCost(goal_images, lpips)
    raise ValueError(f"unknown cost {kind!r}; choose from {list(COST_KINDS)}")
