"""The paper's image encoder, shared by the reward classifier and the learned baselines.

docs/protocol.md ("Reward model"): a conv stack on s0||s stacked channel-wise
(6 channels a view), then FC 512 x 4 and FC to the latent (128). Several views
run as the groups of one grouped convolution, so each camera keeps its own
filters. One deviation: the paper gives kernel 4 / padding 1 for every conv,
which shrinks a 64x64 input to nothing at the last stride-1 layer; the stride-1
layers here pad "same" (kernel 4 kept), so 64x64 ends at 256 x 2 x 2.
"""

from __future__ import annotations

import torch
from torch import nn

# (channels, kernel, stride) of each convolution
CONV_SPEC = ((32, 4, 2), (32, 4, 1), (64, 4, 2), (64, 4, 2), (128, 4, 2), (128, 4, 1), (256, 4, 2), (256, 4, 1))


def conv_out_size(size: int) -> int:
    for _, k, s in CONV_SPEC:
        size = size if s == 1 else (size + 2 - k) // s + 1
    return size


def he_init(modules) -> None:
    """He (Kaiming normal) weights, zero biases, for every conv and linear layer in ``modules``.

    With PyTorch's default init (a third of He's variance) the difference between two images shrinks ~3x per
    layer through these 12 ReLU layers: at init the encoder's output varied by 3e-7 across our frames, and
    neither the reward nor LCBC left the class prior / the text-only solution. He keeps it at ~0.02.
    """
    for m in modules:
        if isinstance(m, (nn.Conv2d, nn.Linear)):
            nn.init.kaiming_normal_(m.weight, nonlinearity="relu")
            nn.init.zeros_(m.bias)


class ConvEncoder(nn.Module):
    """(s0, s) float (B, V, 3, H, W) in [0, 1] -> (B, latent).

    ``conv_width`` scales every conv's channels (1 = the paper's stack; tests use a narrow one).
    ``init=False`` leaves PyTorch's default init, for a caller that He-inits the whole model in one pass
    (the reward classifier does, so its weights draw from the random stream in their historic order).
    """

    def __init__(self, views: int = 1, image_size: int = 64, latent: int = 128, fc_width: int = 512,
                 fc_layers: int = 4, conv_width: float = 1.0, init: bool = True):
        super().__init__()
        if conv_width <= 0:
            raise ValueError(f"conv_width must be > 0, got {conv_width}")
        side = conv_out_size(image_size)
        if side < 1:
            raise ValueError(f"image size {image_size} is too small for the conv stack")
        layers, cin = [], 6
        for c, k, s in CONV_SPEC:
            c = max(1, int(round(c * conv_width)))
            if s == 1:  # "same" for an even kernel: one pixel before, k-2 after
                layers.append(nn.ZeroPad2d((1, k - 2, 1, k - 2)))
            layers += [nn.Conv2d(cin * views, c * views, k, s, 0 if s == 1 else 1, groups=views),
                       nn.ReLU(inplace=True)]
            cin = c
        self.conv = nn.Sequential(*layers, nn.Flatten())
        fcs, width = [], cin * views * side * side
        for _ in range(fc_layers):
            fcs += [nn.Linear(width, fc_width), nn.ReLU(inplace=True)]
            width = fc_width
        self.fc = nn.Sequential(*fcs, nn.Linear(width, latent))
        self.views, self.image_size, self.latent = views, image_size, latent
        if init:
            he_init(self.modules())

    def forward(self, s0: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        b, v, _, h, w = s.shape
        x = torch.cat([s0, s], dim=2).reshape(b, v * 6, h, w) - 0.5
        return self.fc(self.conv(x))


def mlp(width_in: int, width: int, layers: int, dropout: float = 0.0) -> tuple[nn.Sequential, int]:
    """``layers`` x (Linear, ReLU[, Dropout]); returns the stack and its output width."""
    mods: list[nn.Module] = []
    for _ in range(layers):
        mods += [nn.Linear(width_in, width), nn.ReLU(inplace=True)]
        if dropout > 0:
            mods.append(nn.Dropout(dropout))
        width_in = width
    return nn.Sequential(*mods), width_in
