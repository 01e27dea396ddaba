"""The LOReL reward classifier R(s0, s, l) -> P(s completes l from s0).

Architecture (docs/protocol.md, "Reward model"): the shared conv encoder
(lorel.core.nets.ConvEncoder) on s0||s to a latent of 128, concatenated with
the text embedding, head FC L, L, L (ReLU, dropout 0.2) -> 1. Weights start
from He init rather than PyTorch's default (see ``_init_weights``).
"""

from __future__ import annotations

import torch
from torch import nn

from ..core.nets import ConvEncoder, he_init, mlp
from ..text import ScratchTextEncoder


class RewardClassifier(nn.Module):
    """Logits of the reward; ``torch.sigmoid`` of them is the reward in [0, 1]."""

    def __init__(self, text_dim: int, views: int = 1, image_size: int = 64, latent: int = 128,
                 fc_width: int = 512, fc_layers: int = 4, dropout: float = 0.2,
                 text_encoder: ScratchTextEncoder | None = None, conv_width: float = 1.0):
        super().__init__()
        self.hparams = dict(text_dim=text_dim, views=views, image_size=image_size, latent=latent,
                            fc_width=fc_width, fc_layers=fc_layers, dropout=dropout, conv_width=conv_width)
        self.views = views
        self.image_size = image_size
        self.encoder = ConvEncoder(views, image_size, latent, fc_width, fc_layers, conv_width, init=False)
        head, width = mlp(latent + text_dim, latent, 3, dropout)
        self.head = nn.Sequential(*head, nn.Linear(width, 1))
        self._init_weights()
        # -PM ablation: the text encoder is part of the model and trained with it.
        self.text = text_encoder

    def _init_weights(self) -> None:
        """He init (lorel.core.nets.he_init) of the encoder and the head but its last layer. With PyTorch's
        default the FC biases swamp what is left of the image signal: at the start swapping s0 and s changed
        the logit by less than 1e-5, and training sat at the class prior for the first hundred-odd steps."""
        he_init(list(self.encoder.conv) + list(self.encoder.fc) + list(self.head)[:-1])

    def image_features(self, s0: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        """s0, s: float (B, V, 3, H, W) in [0, 1] -> (B, latent)."""
        return self.encoder(s0, s)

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
