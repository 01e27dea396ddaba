"""Episodes of a snapshot as training tensors."""

from __future__ import annotations

import numpy as np
import torch

from ..core.images import to_float_images
from ..data.snapshot import Snapshot


class EpisodeTensors:
    """Some episodes of a snapshot in memory as uint8, batches made on the fly.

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
        self.hand: torch.Tensor | None = None  # hand_walk training: each episode's measured hand start (N, 3)

    def __len__(self) -> int:
        return self.frames.shape[0]

    @property
    def steps(self) -> int:
        return self.actions.shape[1]

    def batch(self, rows: torch.Tensor, device: torch.device | str = "cpu"):
        """(context (B, V, 3, H, W), actions (B, T, A), targets uint8 (B, T, V, H, W, 3)) on device."""
        fr = self.frames[rows].to(device)  # (B, V, T+1, H, W, 3)
        ctx = to_float_images(fr[:, :, 0])
        targets = fr[:, :, 1:].transpose(1, 2)
        return ctx, self.actions[rows].to(device), targets

    def frames_at(self, rows: torch.Tensor, steps: torch.Tensor, device: torch.device | str = "cpu",
                  pin: bool = False) -> torch.Tensor:
        """uint8 (B, len(steps), V, H, W, 3): only these frames of these episodes (a training step decodes a
        few of the 50, so gathering every frame of each episode copied ~8x the bytes it used)."""
        fr = self.frames[rows[:, None], :, steps[None, :]]
        if pin:
            fr = fr.pin_memory()
        return fr.to(device, non_blocking=True)
