"""The LOReL reward classifier R(s0, s, l) -> P(s completes l from s0).

Architecture of FACTS.md: a conv stack on s0||s (channel-stacked, 6 channels
per view; several views run as groups of one grouped convolution so each
camera keeps its own filters), FC 512 x 4, FC to L=128, concatenated with the
text embedding, head FC L, L, L (ReLU, dropout 0.2) -> 1.

One deviation: FACTS lists kernel 4 / padding 1 for every conv, which shrinks
a 64x64 input to 0x0 at the last stride-1 layer; the stride-1 layers here use
"same" padding (kernel 4 kept), so 64x64 ends at 256 x 2 x 2. And weights
start from He init rather than PyTorch's default (see ``_init_weights``).
"""

from __future__ import annotations

import torch
from torch import nn

from ..text import ScratchTextEncoder

CONV_SPEC = ((32, 4, 2), (32, 4, 1), (64, 4, 2), (64, 4, 2), (128, 4, 2), (128, 4, 1), (256, 4, 2), (256, 4, 1))


def _conv_out(size: int) -> int:
    for _, k, s in CONV_SPEC:
        size = size if s == 1 else (size + 2 - k) // s + 1
    return size


class RewardClassifier(nn.Module):
    """Logits of the reward; ``torch.sigmoid`` of them is the reward in [0, 1]."""

    def __init__(self, text_dim: int, views: int = 1, image_size: int = 64, latent: int = 128,
                 fc_width: int = 512, fc_layers: int = 4, dropout: float = 0.2,
                 text_encoder: ScratchTextEncoder | None = None):
        super().__init__()
        if _conv_out(image_size) < 1:
            raise ValueError(f"image size {image_size} is too small for the conv stack")
        self.hparams = dict(text_dim=text_dim, views=views, image_size=image_size, latent=latent,
                            fc_width=fc_width, fc_layers=fc_layers, dropout=dropout)
        self.views = views
        self.image_size = image_size
        layers, cin = [], 6
        for c, k, s in CONV_SPEC:
            if s == 1:  # "same" for an even kernel: one pixel before, k-2 after
                layers.append(nn.ZeroPad2d((1, k - 2, 1, k - 2)))
            layers += [nn.Conv2d(cin * views, c * views, k, s, 0 if s == 1 else 1, groups=views),
                       nn.ReLU(inplace=True)]
            cin = c
        self.conv = nn.Sequential(*layers, nn.Flatten())
        side = _conv_out(image_size)
        fcs, width = [], cin * views * side * side
        for _ in range(fc_layers):
            fcs += [nn.Linear(width, fc_width), nn.ReLU(inplace=True)]
            width = fc_width
        self.image_fc = nn.Sequential(*fcs, nn.Linear(width, latent))
        head, width = [], latent + text_dim
        for _ in range(3):
            head += [nn.Linear(width, latent), nn.ReLU(inplace=True), nn.Dropout(dropout)]
            width = latent
        self.head = nn.Sequential(*head, nn.Linear(width, 1))
        self._init_weights()
        # -PM ablation: the text encoder is part of the model and trained with it.
        self.text = text_encoder

    def _init_weights(self) -> None:
        """He init. With PyTorch's default init the activations shrink ~30x (RMS) through the plain ReLU conv
        stack and the FC biases then swamp what is left: at the start swapping s0 and s changes the logit by
        less than 1e-5, and training sat at the class prior for the first hundred-odd steps."""
        for m in list(self.conv) + list(self.image_fc) + list(self.head)[:-1]:
            if isinstance(m, (nn.Conv2d, nn.Linear)):
                nn.init.kaiming_normal_(m.weight, nonlinearity="relu")
                nn.init.zeros_(m.bias)

    def image_features(self, s0: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        """s0, s: float (B, V, 3, H, W) in [0, 1] -> (B, latent)."""
        b, v, _, h, w = s.shape
        x = torch.cat([s0, s], dim=2).reshape(b, v * 6, h, w) - 0.5
        return self.image_fc(self.conv(x))

    def forward(self, s0: torch.Tensor, s: torch.Tensor, text_emb: torch.Tensor | None = None,
                tokens: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
                text_noise: float = 0.0) -> torch.Tensor:
        """Either ``text_emb`` (B, D) from a frozen encoder, or ``tokens`` = (ids, lengths, row of each sample)
        for the scratch encoder. ``text_noise`` adds U(-n, n) to the embedding in training mode."""
        if tokens is not None:
            if self.text is None:
                raise ValueError("this model has no trainable text encoder; pass text_emb")
            ids, lengths, rows = tokens
            text_emb = self.text(ids, lengths)[rows]
        if text_emb is None:
            raise ValueError("pass text_emb or tokens")
        if self.training and text_noise > 0:
            text_emb = text_emb + (torch.rand_like(text_emb) * 2 - 1) * text_noise
        z = torch.cat([self.image_features(s0, s), text_emb], dim=1)
        return self.head(z).squeeze(1)
