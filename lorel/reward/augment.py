"""Image augmentation for reward training, on the batch tensor, in a few batched tensor ops.

docs/protocol.md ("Training"): colour jitter 0.02 (brightness, contrast, saturation, hue) and a
random affine (translate 0.1, scale 0.9-1.1; the original code also rotates up to 20 degrees, off
here by default and selectable). s0 and s of one sample get the *same* random parameters: the
classifier compares the two frames, and an independent shift would look like object motion.

Why not kornia's ColorJitter + RandomAffine (what this module used before): they cost 0.32-0.44 s a
training step here, more than the model's forward and backward together in bf16. The transforms and
ranges are the same; the arithmetic is folded:

* colour: brightness (x b), contrast (blend with the image's mean grey, factor c), saturation
  (blend with the pixel's grey, factor s) and hue (a rotation by h turns about the grey axis) are
  each linear in the pixel, so the four compose into one 3x3 matrix and an offset per image,
  applied in one batched matmul. Two differences from kornia, both far below the 2 % ranges:
  the order is fixed (brightness, contrast, saturation, hue) where kornia draws one per call, and
  hue turns about the grey axis in RGB instead of shifting H in HSV;
* geometry: one affine_grid + grid_sample (bilinear, border padding) per batch, on s0 and s
  stacked as channels, so the two frames get exactly the same warp.

Every random number comes from the ``generator`` passed in (the training step's own), so a batch
can be prepared ahead of its step, in another thread, and still be the batch of that step.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

# ITU-R 601 luma, as torchvision's and kornia's rgb_to_grayscale
GREY = (0.299, 0.587, 0.114)


def _uniform(n: int, lo: float, hi: float, g: torch.Generator | None, device) -> torch.Tensor:
    return torch.rand(n, generator=g).to(device) * (hi - lo) + lo


def hue_rotation(turns: torch.Tensor) -> torch.Tensor:
    """(N,) hue shifts in turns -> (N, 3, 3) rotations of RGB about the grey axis (1, 1, 1)/sqrt(3)."""
    a = turns * (2 * math.pi)
    cos, sin = torch.cos(a), torch.sin(a)
    k = 1.0 / 3.0
    r = math.sqrt(k)
    eye = torch.eye(3, dtype=turns.dtype, device=turns.device)
    outer = torch.full((3, 3), k, dtype=turns.dtype, device=turns.device)
    cross = torch.tensor([[0.0, -r, r], [r, 0.0, -r], [-r, r, 0.0]], dtype=turns.dtype, device=turns.device)
    # Rodrigues: R = cos I + (1 - cos) u u^T + sin [u]x
    return cos[:, None, None] * eye + (1 - cos)[:, None, None] * outer + sin[:, None, None] * cross


def colour_matrices(b: torch.Tensor, c: torch.Tensor, s: torch.Tensor, h: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """The per-image colour map x -> A x + (offset factor) * mean_grey(x), for factors (N,) each.

    brightness: x1 = b x; contrast: x2 = c x1 + (1 - c) m1 with m1 = b m (m: the image's mean grey);
    saturation: x3 = s x2 + (1 - s) G x2 (G: grey projection); hue: x4 = R x3. So
    x4 = R S (c b) x + R S 1 (1 - c) b m, with S = s I + (1 - s) G; returned as (A, v) with v the
    colour of the offset per unit of m.
    """
    grey = torch.tensor(GREY, dtype=b.dtype, device=b.device)
    G = torch.ones(3, 1, dtype=b.dtype, device=b.device) * grey[None, :]  # every channel becomes the grey
    eye = torch.eye(3, dtype=b.dtype, device=b.device)
    S = s[:, None, None] * eye + (1 - s)[:, None, None] * G
    RS = hue_rotation(h) @ S
    A = RS * (c * b)[:, None, None]
    v = (RS @ torch.ones(3, 1, dtype=b.dtype, device=b.device)).squeeze(-1) * ((1 - c) * b)[:, None]
    return A, v


class PairAugment(nn.Module):
    def __init__(self, jitter: float = 0.02, translate: float = 0.1, scale: tuple[float, float] = (0.9, 1.1),
                 degrees: float = 0.0):
        super().__init__()
        self.jitter, self.translate, self.scale, self.degrees = float(jitter), float(translate), tuple(scale), \
            float(degrees)
        self.geometric = self.translate > 0 or self.degrees > 0 or self.scale != (1.0, 1.0)

    @staticmethod
    def colour(x: torch.Tensor, params: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
        """x: (N, 3k, H, W), k frames of each image stacked as channels, all mapped by the same ``params`` (from
        ``colour_matrices``), each frame with its own mean grey: one block-diagonal batched matmul."""
        A, v = params
        n, ch = x.shape[:2]
        k = ch // 3
        flat = x.reshape(n, ch, -1)
        grey = torch.tensor(GREY, dtype=x.dtype, device=x.device)
        m = flat.mean(2).reshape(n, k, 3) @ grey  # (N, k): each frame's mean grey
        big = torch.block_diag(*[torch.ones(3, 3, dtype=x.dtype, device=x.device)] * k)  # (3k, 3k) mask
        Ak = A.to(x.dtype).repeat(1, k, k) * big
        out = torch.bmm(Ak, flat)
        out += (v[:, None, :] * m[:, :, None]).reshape(n, ch, 1)
        return out.reshape(x.shape)

    def affine(self, n: int, g: torch.Generator | None, device, dtype) -> torch.Tensor:
        """(N, 2, 3) sampling grids' matrices: the inverse of a rotation + scale + shift about the centre."""
        t = self.translate
        tx, ty = _uniform(n, -t, t, g, device), _uniform(n, -t, t, g, device)
        sc = _uniform(n, self.scale[0], self.scale[1], g, device)
        ang = _uniform(n, -self.degrees, self.degrees, g, device) * (math.pi / 180)
        # The grid maps output coordinates (in [-1, 1]) to input ones: the inverse of the forward warp
        # "scale by sc, rotate by ang, shift by (tx, ty) of the image" (a shift of t of the width is 2t in [-1, 1]).
        cos, sin = torch.cos(ang) / sc, torch.sin(ang) / sc
        theta = torch.stack([torch.stack([cos, sin, -(cos * 2 * tx + sin * 2 * ty)], 1),
                             torch.stack([-sin, cos, -(-sin * 2 * tx + cos * 2 * ty)], 1)], 1)
        return theta.to(dtype)

    @staticmethod
    def grid(theta: torch.Tensor, h: int, w: int) -> torch.Tensor:
        """F.affine_grid(theta, (N, C, h, w), align_corners=False), built by broadcasting (cheaper here)."""
        xs = (torch.arange(w, dtype=theta.dtype, device=theta.device) * 2 + 1) / w - 1
        ys = (torch.arange(h, dtype=theta.dtype, device=theta.device) * 2 + 1) / h - 1
        t = theta[:, :, :, None, None]  # (N, 2, 3, 1, 1)
        out = t[:, :, 0] * xs[None, None, None, :] + t[:, :, 1] * ys[None, None, :, None] + t[:, :, 2]
        return out.permute(0, 2, 3, 1)  # (N, h, w, 2)

    @torch.no_grad()
    def forward(self, s0: torch.Tensor, s: torch.Tensor, generator: torch.Generator | None = None
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """s0, s: (B, V, 3, H, W) float in [0, 1]; each view of each sample gets its own parameters, shared by
        its s0 and s. Random numbers from ``generator`` (the global stream if None)."""
        shape = s0.shape
        n, (h, w) = shape[0] * shape[1], shape[-2:]
        x = torch.cat([s0.reshape(n, 3, h, w), s.reshape(n, 3, h, w)], 1)  # (N, 6, H, W)
        if self.jitter > 0:
            j, dev = self.jitter, x.device
            params = colour_matrices(_uniform(n, 1 - j, 1 + j, generator, dev), _uniform(n, 1 - j, 1 + j, generator,
                                                                                           dev),
                                     _uniform(n, 1 - j, 1 + j, generator, dev), _uniform(n, -j, j, generator, dev))
            x = self.colour(x, params)
        if self.geometric:
            grid = self.grid(self.affine(n, generator, x.device, x.dtype), h, w)
            x = F.grid_sample(x, grid, mode="bilinear", padding_mode="border", align_corners=False)
        x = x.clamp_(0, 1)
        return x[:, :3].reshape(shape), x[:, 3:].reshape(shape)
