"""Networks of the learned baselines: the LOReL image encoder with a policy head or a Q head.

The image encoder is the reward model's conv stack (FACTS.md) on s0||s stacked
channel-wise, so the baselines differ from LOReL only in what they learn, not
in what they see. As in lorel.reward.model, the stride-1 convolutions use
"same" padding: FACTS' kernel 4 / padding 1 everywhere would shrink a 64x64
input to nothing. It is a copy rather than an import because the reward model
does not expose its encoder on its own, and a baseline checkpoint must not
change when the reward code does.
"""

from __future__ import annotations

import torch
from torch import nn

CONV_SPEC = ((32, 4, 2), (32, 4, 1), (64, 4, 2), (64, 4, 2), (128, 4, 2), (128, 4, 1), (256, 4, 2), (256, 4, 1))


def conv_out_size(size: int) -> int:
    for _, k, s in CONV_SPEC:
        size = size if s == 1 else (size + 2 - k) // s + 1
    return size


def to_float_images(x: torch.Tensor) -> torch.Tensor:
    """uint8 (B, V, H, W, 3) -> float (B, V, 3, H, W) in [0, 1]."""
    return x.movedim(-1, -3).float().div_(255.0)


class ImageEncoder(nn.Module):
    """(s0, s) float (B, V, 3, H, W) -> (B, latent); several views run as groups of one grouped conv.

    ``conv_width`` scales every conv's channels (1 = FACTS' stack); tests use a narrow one for speed.
    """

    def __init__(self, views: int = 1, image_size: int = 64, latent: int = 128, fc_width: int = 512,
                 fc_layers: int = 4, conv_width: float = 1.0):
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
        self.views = views
        # He initialisation. With PyTorch's default (kaiming_uniform, a=sqrt(5): a third of He's variance) the
        # difference between two images shrinks ~3x per layer through these 12 ReLU layers: on our frames the
        # output varied by 3e-7 across images at init, below float32 resolution of its 0.08 norm, and training
        # (Adam, 1e-4 and 1e-3) never revived it, so the policy saw only the text. He keeps it at ~0.02.
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.Linear)):
                nn.init.kaiming_normal_(m.weight, nonlinearity="relu")
                nn.init.zeros_(m.bias)

    def forward(self, s0: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        b, v, _, h, w = s.shape
        x = torch.cat([s0, s], dim=2).reshape(b, v * 6, h, w) - 0.5
        return self.fc(self.conv(x))


def _mlp(width_in: int, width: int, layers: int) -> tuple[nn.Sequential, int]:
    mods = []
    for _ in range(layers):
        mods += [nn.Linear(width_in, width), nn.ReLU(inplace=True)]
        width_in = width
    return nn.Sequential(*mods), width_in


class BCNet(nn.Module):
    """LCBC: pi(s0, s, l) -> action in [-1, 1]^A (tanh), trained by MSE to the data's actions."""

    def __init__(self, text_dim: int, action_dim: int = 5, views: int = 1, image_size: int = 64,
                 latent: int = 128, fc_width: int = 512, fc_layers: int = 4, head_width: int = 128,
                 head_layers: int = 3, conv_width: float = 1.0):
        super().__init__()
        self.hparams = dict(text_dim=text_dim, action_dim=action_dim, views=views, image_size=image_size,
                            latent=latent, fc_width=fc_width, fc_layers=fc_layers, head_width=head_width,
                            head_layers=head_layers, conv_width=conv_width)
        self.encoder = ImageEncoder(views, image_size, latent, fc_width, fc_layers, conv_width)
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
        self.encoder = ImageEncoder(views, image_size, latent, fc_width, fc_layers, conv_width)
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
