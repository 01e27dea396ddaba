"""Deterministic latent recurrent video predictor.

Why this shape: the simulator is deterministic given the start state and the
actions, and every episode starts at rest, so one context frame pins the future
down; a stochastic model (SV2P, RSSM) would make the planner score several
samples per candidate for the same signal. The recurrent state is a vector, so
rolling 200 candidates x 20 steps costs almost nothing; images are decoded only
for the steps asked for (the planner asks for the last one). The context frame
is encoded once and its feature maps are added into the decoder (U-Net style
skips), and the output is a learnt mask blend of a generated image with the
context frame, so static scenery is copied exactly and the model spends its
capacity on what moved.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..core.nets import ConvTranspose2d


@dataclass
class DynamicsConfig:
    views: int = 1
    image_size: int = 64
    action_dim: int = 5
    enc_channels: list[int] = field(default_factory=lambda: [32, 64, 128, 256])
    dec_channels: list[int] = field(default_factory=lambda: [128, 64, 32, 32])
    hidden: int = 256
    action_embed: int = 64
    mask_bias: float = -2.0  # start close to "copy the context frame"

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "DynamicsConfig":
        names = set(cls.__dataclass_fields__)
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown dynamics model settings: {sorted(unknown)}")
        return cls(**d)


@dataclass
class Context:
    """What a rollout needs from the context frame, computed once and shared by all candidates."""

    frame: Tensor  # (B or 1, V*3, H, W) in [0, 1]
    h0: Tensor  # (B or 1, hidden)
    skips: list[Tensor]  # projected feature maps, coarse to fine

    def expand(self, n: int) -> "Context":
        if self.h0.shape[0] == n:
            return self
        if self.h0.shape[0] != 1:
            raise ValueError(f"context of batch {self.h0.shape[0]} cannot serve {n} candidates")
        return Context(self.frame.expand(n, -1, -1, -1), self.h0.expand(n, -1),
                       [s.expand(n, -1, -1, -1) for s in self.skips])


class LatentRecurrentPredictor(nn.Module):
    """frames: (B, V, 3, H, W) float in [0, 1]; actions: (B, T, A) in [-1, 1]."""

    def __init__(self, cfg: DynamicsConfig):
        super().__init__()
        self.cfg = cfg
        ec, dc = cfg.enc_channels, cfg.dec_channels
        if len(ec) != 4 or len(dc) != 4:
            raise ValueError("enc_channels and dec_channels need 4 entries each")
        if cfg.image_size % 16:
            raise ValueError(f"image_size must be a multiple of 16, got {cfg.image_size}")
        cin = 3 * cfg.views
        self.enc = nn.ModuleList()
        for c in ec:
            self.enc.append(nn.Conv2d(cin, c, 4, 2, 1))
            cin = c
        self.base = cfg.image_size // 16
        self.enc_fc = nn.Linear(ec[3] * self.base * self.base, cfg.hidden)
        # encoder maps at 1/8, 1/4, 1/2 resolution feed decoder stages at the same size
        self.skip = nn.ModuleList([nn.Conv2d(ec[2 - i], dc[i + 1], 1) for i in range(3)])
        self.act = nn.Sequential(nn.Linear(cfg.action_dim, cfg.action_embed), nn.ELU(),
                                 nn.Linear(cfg.action_embed, cfg.action_embed), nn.ELU())
        self.cell = nn.GRUCell(cfg.action_embed, cfg.hidden)
        self.post = nn.Sequential(nn.Linear(cfg.hidden, cfg.hidden), nn.ELU())
        self.dec_fc = nn.Linear(cfg.hidden, dc[0] * self.base * self.base)
        # stride-2 transposed convs: 4 taps per output pixel, cheaper than upsample + 3x3 conv
        self.dec = nn.ModuleList([ConvTranspose2d(dc[i], dc[i + 1], 4, 2, 1) for i in range(3)])
        self.out = ConvTranspose2d(dc[3], 4 * cfg.views, 4, 2, 1)
        with torch.no_grad():
            self.out.bias[3 * cfg.views:] = cfg.mask_bias
        # channels-last weights and activations: oneDNN's fast path for (transposed) convs on CPU,
        # about 2-4x faster here than NCHW for the decoder at planning batch sizes
        self.to(memory_format=torch.channels_last)

    # -- pieces --------------------------------------------------------------
    def encode(self, frame: Tensor) -> Context:
        """frame: (B, V, 3, H, W) in [0, 1]."""
        b, v, c, h, w = frame.shape
        if v != self.cfg.views or c != 3 or h != self.cfg.image_size or w != self.cfg.image_size:
            raise ValueError(f"dynamics model expects frames (B, {self.cfg.views}, 3, {self.cfg.image_size}, "
                             f"{self.cfg.image_size}), got {tuple(frame.shape)}")
        x = frame.reshape(b, v * 3, h, w).contiguous(memory_format=torch.channels_last)
        feats = []
        y = x * 2 - 1
        for conv in self.enc:
            y = F.relu(conv(y))
            feats.append(y)
        h0 = torch.tanh(self.enc_fc(y.flatten(1)))
        skips = [proj(feats[2 - i]) for i, proj in enumerate(self.skip)]
        return Context(x, h0, skips)

    def transition(self, h0: Tensor, actions: Tensor) -> Tensor:
        """Recurrent states after each action: (B, T, hidden)."""
        if actions.dim() != 3 or actions.shape[-1] != self.cfg.action_dim:
            raise ValueError(f"actions must be (B, T, {self.cfg.action_dim}), got {tuple(actions.shape)}")
        emb = self.act(actions)
        h, out = h0, []
        for t in range(actions.shape[1]):
            h = self.cell(emb[:, t], h)
            out.append(h)
        return torch.stack(out, 1)

    def decode(self, ctx: Context, hs: Tensor) -> Tensor:
        """hs: (B, K, hidden) -> frames (B, K, V, 3, H, W); context shared across the K steps."""
        b, k, _ = hs.shape
        v, s = self.cfg.views, self.cfg.image_size
        dc = self.cfg.dec_channels
        y = self.dec_fc(self.post(hs.reshape(b * k, -1))).view(b * k, dc[0], self.base, self.base)
        y = F.relu(y).contiguous(memory_format=torch.channels_last)

        def rep(t: Tensor) -> Tensor:  # (b, C, H, W) -> (b*k, C, H, W), channels-last as the conv outputs are
            c, hh, ww = t.shape[1:]
            t = t.permute(0, 2, 3, 1).unsqueeze(1).expand(b, k, hh, ww, c).reshape(b * k, hh, ww, c)
            return t.permute(0, 3, 1, 2)

        for conv, sk in zip(self.dec, ctx.skips):
            y = F.relu(conv(y) + rep(sk))
        # one fp32 copy of the 4V output channels (kept channels-last), one sigmoid, rgb and mask as views of it
        # (split, whose backward is one concatenation), and the blend broadcast over the K steps instead of
        # copying the context frame K times: the training step's forward pass 87 -> 56 ms here (batch 32 x 6)
        y = self.out(y).float().sigmoid().view(b, k, 4 * v, s, s)
        rgb, mask = torch.split(y, [3 * v, v], dim=2)
        rgb, mask = rgb.view(b, k, v, 3, s, s), mask.view(b, k, v, 1, s, s)
        frame = ctx.frame.float().reshape(-1, 1, v, 3, s, s)
        return torch.lerp(frame, rgb, mask)  # mask * rgb + (1 - mask) * frame: (b, K, V, 3, H, W)

    # -- use -----------------------------------------------------------------
    def forward(self, frame: Tensor, actions: Tensor, steps: Tensor | list[int] | None = None) -> Tensor:
        """Predicted frames after the given steps (1-based; default all): (B, K, V, 3, H, W)."""
        return self.forward_with(self.decode, frame, actions, steps)

    def forward_with(self, decode, frame: Tensor, actions: Tensor, steps=None) -> Tensor:
        """``forward`` with ``decode`` as the decoder (DecoderCompiled passes its compiled one)."""
        ctx = self.encode(frame)
        hs = self.transition(ctx.h0, actions)
        if steps is not None:
            idx = torch.as_tensor(steps, dtype=torch.long, device=hs.device) - 1
            hs = hs.index_select(1, idx)
        return decode(ctx, hs)

    @torch.no_grad()
    def predict_final(self, ctx: Context, actions: Tensor) -> Tensor:
        """Only the last frame of each candidate: (B, V, 3, H, W) float32; ctx may have batch 1.

        The planner's path (the same function as ``forward(...)[:, -1]``, written for speed): only the
        last recurrent state is kept, a batch-1 context is broadcast rather than copied per candidate, and
        the output head runs as three passes (cast, sigmoid, lerp) instead of eight, which under bf16
        autocast took longer than the transposed convolutions (docs/protocol.md, "Planner")."""
        if actions.dim() != 3 or actions.shape[-1] != self.cfg.action_dim:
            raise ValueError(f"actions must be (B, T, {self.cfg.action_dim}), got {tuple(actions.shape)}")
        n, cb = actions.shape[0], ctx.h0.shape[0]
        if cb not in (1, n):
            raise ValueError(f"context of batch {cb} cannot serve {n} candidates")
        emb = self.act(actions)
        h = ctx.h0.expand(n, -1)
        for t in range(actions.shape[1]):
            h = self.cell(emb[:, t], h)
        dc, v, s = self.cfg.dec_channels, self.cfg.views, self.cfg.image_size
        y = self.dec_fc(self.post(h)).view(n, dc[0], self.base, self.base)
        y = F.relu(y).contiguous(memory_format=torch.channels_last)
        for conv, sk in zip(self.dec, ctx.skips):
            y = F.relu_(conv(y).add_(sk))  # sk (1 or n, C, H, W) broadcasts
        # one contiguous fp32 copy of the 4V output channels, then views of it: rgb (n, V, 3), mask (n, V, 1)
        y = self.out(y).to(torch.float32, memory_format=torch.contiguous_format).sigmoid_()
        rgb = y[:, :3 * v].view(n, v, 3, s, s)
        mask = y[:, 3 * v:].view(n, v, 1, s, s)
        frame = ctx.frame.float().reshape(cb, v, 3, s, s)
        return torch.lerp(frame, rgb, mask)  # mask * rgb + (1 - mask) * frame


class DecoderCompiled(nn.Module):
    """A LatentRecurrentPredictor with only its decoder under torch.compile: what training compiles for this
    family. The decoder (transposed convs, the skips' adds, the ReLUs, the output head) becomes one compiled
    graph forward and backward, so its elementwise passes over the K decoded frames are fused; the encoder and
    the GRU loop stay eager (compiling the whole model, loop and all, took 400 s here and ran no faster).
    ``model`` is the trained module itself: same parameters, same checkpoints."""

    def __init__(self, model: LatentRecurrentPredictor):
        super().__init__()
        self.model = model
        self.compiled_decode = torch.compile(model.decode, dynamic=False)

    def forward(self, frame: Tensor, actions: Tensor, steps: Tensor | list[int] | None = None) -> Tensor:
        return self.model.forward_with(self.compiled_decode, frame, actions, steps)


MODEL_CLASSES = {"LatentRecurrentPredictor": LatentRecurrentPredictor}
