"""Each episode's last frame as a dynamics model predicts it: what a reward trained toward predicted frames sees.

Why: the planner never shows the reward a real final frame. It scores (s0, f(s0, a_1..a_H)), the dynamics
model's prediction after H actions, and the prediction is blurrier and sometimes wrong about small objects.
A reward trained only on real frames ranks the model's frames worse than real ones (results/small, the ranking
diagnostic: 3-12 points of elite share lost by every reward). The snapshot's episodes are H actions long, so
``f(s_0 of episode e, actions of e)`` is exactly the kind of frame the planner will score, for a start state and
actions whose outcome (the episode's labels) is known.

``predicted_finals`` rolls a dynamics checkpoint over every episode once (batched, fp32, no augmentation) and
keeps the result as uint8 (N, V, H, W, 3) beside the run in ``predicted_frames.npy``, with
``predicted_frames.json`` naming the snapshot and the checkpoint by content hash: a resumed run reuses it, a run
pointed at another model or snapshot recomputes it. Both files are written atomically.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import torch

from ..core.atomic import atomic_path, atomic_write_text
from ..core.images import to_float_images
from ..data.snapshot import Snapshot

CACHE, CACHE_META = "predicted_frames.npy", "predicted_frames.json"


class PredictedFramesError(ValueError):
    """A dynamics checkpoint that cannot predict this snapshot's frames (the message says which and why)."""


def _progress(total: int, show: bool):
    from tqdm.auto import tqdm

    return tqdm(total=total, desc="predicted last frames", unit="ep", disable=not show, mininterval=5.0)


@torch.no_grad()
def predict_finals(snapshot: Snapshot, dynamics: str | os.PathLike, device: str | torch.device = "cpu",
                   batch: int = 256, progress: bool = False) -> np.ndarray:
    """uint8 (N, V, H, W, 3): for every episode, the model's frame after all of its actions from its first frame."""
    from ..core.checkpoint import CheckpointError
    from ..dynamics import load_dynamics

    try:
        model = load_dynamics(dynamics, device=device).model
    except (CheckpointError, FileNotFoundError) as exc:
        raise PredictedFramesError(f"--predicted-frames {dynamics}: {exc}") from exc
    n, v, t, h, w = snapshot.frames.shape[:5]
    cfg = model.cfg
    if (cfg.views, cfg.image_size) != (v, h) or h != w:
        raise PredictedFramesError(f"--predicted-frames {dynamics}: the model predicts {cfg.views} view(s) of "
                                   f"{cfg.image_size}x{cfg.image_size}, the snapshot {snapshot.path} holds {v} of "
                                   f"{h}x{w}")
    actions = snapshot.actions
    if actions.shape[:2] != (n, t - 1) or actions.shape[2] != cfg.action_dim:
        raise PredictedFramesError(f"--predicted-frames {dynamics}: the model takes {cfg.action_dim}-d actions, the "
                                   f"snapshot {snapshot.path} holds actions {tuple(actions.shape)} for {t} frames")
    out = np.empty((n, v, h, w, 3), np.uint8)
    latent = getattr(model, "latent_dim", 0)
    g = torch.Generator().manual_seed(0)  # a stochastic model: one prior draw of z per episode, the same every run
    with _progress(n, progress) as bar:
        for i in range(0, n, batch):
            sl = slice(i, min(i + batch, n))
            first = to_float_images(np.asarray(snapshot.frames[sl, :, 0]), device)
            act = torch.from_numpy(np.array(actions[sl], np.float32)).to(device)
            z = model.sample_prior(act.shape[0], generator=g, device=device) if latent else None
            final = model.predict_final(model.encode(first), act, z)  # (b, V, 3, H, W) in [0, 1]
            out[sl] = final.clamp(0, 1).mul(255).round().to(torch.uint8).movedim(-3, -1).cpu().numpy()
            bar.update(sl.stop - sl.start)
    return out


def put_predicted(s0: np.ndarray, s: np.ndarray, batch, predicted: np.ndarray, last: int,
                  pick: np.ndarray | None = None) -> None:
    """In place: in the pairs ``pick`` marks (all when None), the real last frame (index ``last``) of the pair's
    episode becomes its predicted one, wherever it sits (s for positives and different-instruction negatives, s0
    for flipped ones). ``batch``: a lorel.reward.sampler.PairBatch whose frames s0 and s were gathered."""
    for frames, t in ((s0, batch.t_first), (s, batch.t_second)):
        k = np.flatnonzero((t == last) if pick is None else pick & (t == last))
        if len(k):
            frames[k] = predicted[batch.episode[k]]


def predicted_finals(snapshot: Snapshot, dynamics: str | os.PathLike, folder: str | os.PathLike,
                     device: str | torch.device = "cpu", progress: bool = False) -> tuple[np.ndarray, str]:
    """(the predicted last frames, the dynamics checkpoint's content hash), from ``folder``'s cache when it was
    made from this snapshot and this checkpoint, else computed and cached there."""
    from ..plan.factory import checkpoint_hash

    try:
        digest = checkpoint_hash(dynamics)
    except FileNotFoundError as exc:
        raise PredictedFramesError(f"--predicted-frames: {exc}") from exc
    folder = Path(folder)
    want = {"snapshot": snapshot.content_hash, "dynamics": digest, "shape": list(snapshot.frames.shape[:2]) +
            list(snapshot.frames.shape[3:])}
    meta, cache = folder / CACHE_META, folder / CACHE
    try:
        if json.loads(meta.read_text()) == want:
            frames = np.load(cache, mmap_mode="r")
            if list(frames.shape) == want["shape"] and frames.dtype == np.uint8:
                return frames, digest
    except (OSError, ValueError):
        pass  # no cache, or an unreadable one: compute
    frames = predict_finals(snapshot, dynamics, device=device, progress=progress)
    folder.mkdir(parents=True, exist_ok=True)
    meta.unlink(missing_ok=True)  # the frames and their description change together: description last
    with atomic_path(cache) as tmp:
        with open(tmp, "wb") as f:
            np.save(f, frames)
    atomic_write_text(meta, json.dumps(want, indent=1))
    return frames, digest


__all__ = ["CACHE", "CACHE_META", "PredictedFramesError", "predict_finals", "predicted_finals", "put_predicted"]
