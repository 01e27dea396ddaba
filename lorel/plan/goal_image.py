"""Goal-image costs for the Pixel and LPIPS baselines: minus the distance of the predicted
final frame to a goal image (higher is better; the original code maximised the LPIPS
distance, a bug not repeated here).

LPIPS needs two weight files that cannot be downloaded here: the ImageNet AlexNet
backbone (torchvision's ``alexnet-owt-*.pth`` state dict) and the LPIPS v0.1 linear
heads (``alex.pth`` from the ``lpips`` package). Point ``LOREL_LPIPS_WEIGHTS`` (or the
``lpips_weights`` option) at a folder holding both; without them the baseline is
reported as not run, never silently replaced.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from .costs import Cost
from .models import Observation, Rollout, images_to_tensor

LPIPS_CHANNELS = (64, 192, 384, 256, 256)


class PixelGoalCost(Cost):
    name = "pixel"
    thread_safe = True

    def __init__(self, goal_images: np.ndarray):
        self.goal = images_to_tensor(goal_images)  # (1, V, 3, H, W)

    def bind(self, s0: Observation):
        def score(r: Rollout) -> Tensor:
            return -((r.frames - self.goal.to(r.frames.device)) ** 2).flatten(1).mean(1)

        return score


class AlexNetFeatures(nn.Module):
    """torchvision's AlexNet ``features`` layout, so its state dict loads as it is."""

    def __init__(self):
        super().__init__()
        self.features = nn.Sequential(
            nn.Conv2d(3, 64, 11, 4, 2), nn.ReLU(), nn.MaxPool2d(3, 2),
            nn.Conv2d(64, 192, 5, padding=2), nn.ReLU(), nn.MaxPool2d(3, 2),
            nn.Conv2d(192, 384, 3, padding=1), nn.ReLU(),
            nn.Conv2d(384, 256, 3, padding=1), nn.ReLU(),
            nn.Conv2d(256, 256, 3, padding=1), nn.ReLU(),
        )
        self.taps = (1, 4, 7, 9, 11)

    def forward(self, x):
        outs = []
        for i, layer in enumerate(self.features):
            x = layer(x)
            if i in self.taps:
                outs.append(x)
        return outs


class LPIPS(nn.Module):
    def __init__(self):
        super().__init__()
        self.net = AlexNetFeatures()
        self.lins = nn.ModuleList(nn.Conv2d(c, 1, 1, bias=False) for c in LPIPS_CHANNELS)
        self.register_buffer("shift", torch.tensor([-0.030, -0.088, -0.188]).view(1, 3, 1, 1))
        self.register_buffer("scale", torch.tensor([0.458, 0.448, 0.450]).view(1, 3, 1, 1))

    def forward(self, a: Tensor, b: Tensor) -> Tensor:
        """a, b: (B, 3, H, W) in [0, 1] -> (B,) distances."""
        fa = self.net(((a * 2 - 1) - self.shift) / self.scale)
        fb = self.net(((b * 2 - 1) - self.shift) / self.scale)
        d = 0
        for lin, x, y in zip(self.lins, fa, fb):
            x = x / (x.pow(2).sum(1, keepdim=True).sqrt() + 1e-10)
            y = y / (y.pow(2).sum(1, keepdim=True).sqrt() + 1e-10)
            d = d + lin((x - y) ** 2).mean((2, 3)).squeeze(1)
        return d


def load_lpips(folder: str | os.PathLike | None = None) -> LPIPS:
    where = folder or os.environ.get("LOREL_LPIPS_WEIGHTS", "")
    need = "need the AlexNet backbone state dict (alexnet*.pth) and the LPIPS v0.1 linear heads (alex.pth)"
    if not where:
        raise FileNotFoundError(f"LPIPS weights not found: no folder given (--lpips-weights or LOREL_LPIPS_WEIGHTS); {need}")
    folder = Path(where).expanduser()
    backbone = sorted(folder.glob("alexnet*.pth")) if folder.is_dir() else []
    linear = folder / "alex.pth"
    if not backbone or not linear.is_file():
        raise FileNotFoundError(f"LPIPS weights not found in {folder}: {need}")
    m = LPIPS()
    sd = torch.load(backbone[0], map_location="cpu", weights_only=True)
    m.net.load_state_dict({k: v for k, v in sd.items() if k.startswith("features.")})
    lin = torch.load(linear, map_location="cpu", weights_only=True)
    m.lins.load_state_dict({k.replace("lin", "").replace(".model.1", ""): v for k, v in lin.items()})
    from .factory import checkpoint_hash

    m.version = f"lpips-alex/sha:{checkpoint_hash(folder)[:12]}"
    return m.eval().requires_grad_(False)


class LpipsGoalCost(Cost):
    name = "lpips"
    thread_safe = True  # the network is eval-mode, read only

    def __init__(self, goal_images: np.ndarray, lpips: LPIPS):
        self.goal = images_to_tensor(goal_images)
        self.lpips = lpips

    @property
    def version(self) -> str:
        return getattr(self.lpips, "version", self.name)

    def bind(self, s0: Observation):
        @torch.no_grad()
        def score(r: Rollout) -> Tensor:
            m, v = r.frames.shape[:2]
            g = self.goal.expand(m, -1, -1, -1, -1)
            return -self.lpips(r.frames.flatten(0, 1), g.flatten(0, 1)).view(m, v).mean(1)

        return score
