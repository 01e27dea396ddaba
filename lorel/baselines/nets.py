"""Networks of the learned baselines: the LOReL image encoder with a policy head or a Q head.

The image encoder is the reward model's (lorel.core.nets.ConvEncoder, docs/protocol.md) on s0||s
stacked channel-wise, so the baselines differ from LOReL only in what they learn, not in what they see.
"""

from __future__ import annotations

import torch
from torch import nn

from ..core.nets import ConvEncoder
from ..core.nets import mlp as _mlp


class BCNet(nn.Module):
    """LCBC: pi(s0, s, l) -> action in [-1, 1]^A (tanh), trained by MSE to the data's actions."""

    def __init__(self, text_dim: int, action_dim: int = 5, views: int = 1, image_size: int = 64,
                 latent: int = 128, fc_width: int = 512, fc_layers: int = 4, head_width: int = 128,
                 head_layers: int = 3, conv_width: float = 1.0):
        super().__init__()
        self.hparams = dict(text_dim=text_dim, action_dim=action_dim, views=views, image_size=image_size,
                            latent=latent, fc_width=fc_width, fc_layers=fc_layers, head_width=head_width,
                            head_layers=head_layers, conv_width=conv_width)
        self.encoder = ConvEncoder(views, image_size, latent, fc_width, fc_layers, conv_width)
        self.head, w = _mlp(latent + text_dim, head_width, head_layers)
        self.out = nn.Linear(w, action_dim)

    def forward(self, s0: torch.Tensor, s: torch.Tensor, text: torch.Tensor) -> torch.Tensor:
        z = torch.cat([self.encoder(s0, s), text], dim=1)
        return torch.tanh(self.out(self.head(z)))


class QNet(nn.Module):
    """LCRL: Q(s0, s, l, a) as a logit; sigmoid(logit) in [0, 1] is the value (rewards are 0/1).

    ``features`` runs the image encoder and the state/text part of the first head
    layer once per state; ``q_logits`` then scores any number of actions per
    state, which is what the sampled-action max of the TD target and of act()
    needs without re-running the convolutions.
    """

    def __init__(self, text_dim: int, action_dim: int = 5, views: int = 1, image_size: int = 64,
                 latent: int = 128, fc_width: int = 512, fc_layers: int = 4, head_width: int = 128,
                 head_layers: int = 3, action_embed: int = 64, conv_width: float = 1.0):
        super().__init__()
        if head_layers < 1:
            raise ValueError("QNet needs at least one head layer")
        self.hparams = dict(text_dim=text_dim, action_dim=action_dim, views=views, image_size=image_size,
                            latent=latent, fc_width=fc_width, fc_layers=fc_layers, head_width=head_width,
                            head_layers=head_layers, action_embed=action_embed, conv_width=conv_width)
        self.action_dim = action_dim
        self.encoder = ConvEncoder(views, image_size, latent, fc_width, fc_layers, conv_width)
        self.action = nn.Sequential(nn.Linear(action_dim, action_embed), nn.ReLU(inplace=True))
        # First head layer on concat(image, text, action embedding), split so the
        # state part is computed once per state: W [z; e(a)] = W_z z + W_a e(a).
        self.first_state = nn.Linear(latent + text_dim, head_width)
        self.first_action = nn.Linear(action_embed, head_width, bias=False)
        self.head, w = _mlp(head_width, head_width, head_layers - 1)
        self.out = nn.Linear(w, 1)

    def features(self, s0: torch.Tensor, s: torch.Tensor, text: torch.Tensor) -> torch.Tensor:
        return self.first_state(torch.cat([self.encoder(s0, s), text], dim=1))

    def q_logits(self, feats: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """feats (B, W), actions (B, K, A) -> logits (B, K)."""
        h = torch.relu(feats.unsqueeze(1) + self.first_action(self.action(actions)))
        return self.out(self.head(h)).squeeze(-1)

    def forward(self, s0: torch.Tensor, s: torch.Tensor, text: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """One action per state: (B, A) -> logits (B,)."""
        return self.q_logits(self.features(s0, s, text), action.unsqueeze(1)).squeeze(1)


MODEL_CLASSES = {"BCNet": BCNet, "QNet": QNet}
