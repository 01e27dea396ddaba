"""Image augmentation for reward training (kornia, on the batch tensor).

docs/protocol.md ("Training"): colour jitter 0.02 (brightness, contrast, saturation, hue) and a
random affine (translate 0.1, scale 0.9-1.1; the original code also rotates
up to 20 degrees, off here by default and selectable). s0 and s of one sample
get the *same* random parameters: the classifier compares the two frames, and
an independent shift would look like object motion.
"""

from __future__ import annotations

import kornia.augmentation as K
import torch
from torch import nn


class PairAugment(nn.Module):
    def __init__(self, jitter: float = 0.02, translate: float = 0.1, scale: tuple[float, float] = (0.9, 1.1),
                 degrees: float = 0.0):
        super().__init__()
        self.ops = nn.ModuleList()
        if jitter > 0:
            self.ops.append(K.ColorJitter(jitter, jitter, jitter, jitter, p=1.0))
        if translate > 0 or degrees > 0 or tuple(scale) != (1.0, 1.0):
            self.ops.append(K.RandomAffine(degrees=degrees, translate=(translate, translate), scale=tuple(scale),
                                           p=1.0, padding_mode="border"))

    @torch.no_grad()
    def forward(self, s0: torch.Tensor, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """s0, s: (B, V, 3, H, W) float in [0, 1]; each view of each sample gets its own parameters."""
        shape = s0.shape
        x0, x1 = s0.reshape(-1, *shape[2:]), s.reshape(-1, *shape[2:])
        for op in self.ops:
            params = op.forward_parameters(x0.shape)
            x0, x1 = op(x0, params=params), op(x1, params=params)
        return x0.reshape(shape).clamp_(0, 1), x1.reshape(shape).clamp_(0, 1)
