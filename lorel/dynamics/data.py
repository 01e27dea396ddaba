"""Episodes of a snapshot as training tensors, and the held-out split."""

from __future__ import annotations

import hashlib

import numpy as np
import torch

from ..data.snapshot import Snapshot


def split_indices(n: int, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Episode-level split, a pure function of (n, fraction, seed) so the report can redo it."""
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    perm = np.random.default_rng(seed).permutation(n)
    n_val = int(round(n * val_fraction))
    if val_fraction > 0 and n >= 2:
        n_val = max(1, n_val)
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])


def indices_digest(idx: np.ndarray) -> str:
    return hashlib.sha256(np.asarray(idx, np.int64).tobytes()).hexdigest()[:16]


def to_float_frames(frames: torch.Tensor) -> torch.Tensor:
    """uint8 (..., H, W, 3) -> float (..., 3, H, W) in [0, 1]."""
    return frames.movedim(-1, -3).float().div_(255.0)


class EpisodeTensors:
    """All episodes of a snapshot in memory as uint8, batches made on the fly.

    frames (N, V, T, H, W, 3) uint8; actions (N, T-1, A) float32.
    """

    def __init__(self, snapshot: Snapshot, indices: np.ndarray | None = None):
        idx = np.arange(len(snapshot)) if indices is None else np.asarray(indices)
        self.frames = torch.from_numpy(np.ascontiguousarray(snapshot.frames[idx]))
        self.actions = torch.from_numpy(np.ascontiguousarray(snapshot.actions[idx])).float()
        if self.frames.shape[2] != self.actions.shape[1] + 1:
            raise ValueError(f"{snapshot.path}: {self.frames.shape[2]} frames but {self.actions.shape[1]} actions "
                             "per episode (expected one more frame than actions)")
        self.indices = idx

    def __len__(self) -> int:
        return self.frames.shape[0]

    @property
    def steps(self) -> int:
        return self.actions.shape[1]

    def batch(self, rows: torch.Tensor, device: torch.device | str = "cpu"):
        """(context (B, V, 3, H, W), actions (B, T, A), targets uint8 (B, T, V, H, W, 3)) on device."""
        fr = self.frames[rows].to(device)  # (B, V, T+1, H, W, 3)
        ctx = to_float_frames(fr[:, :, 0])
        targets = fr[:, :, 1:].transpose(1, 2)
        return ctx, self.actions[rows].to(device), targets
