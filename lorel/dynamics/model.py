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

StochasticLatentPredictor is the same network with a latent code z, one per
sequence (SV2P's time-invariant latent): at training z comes from a posterior
that sees the context and the last frame, at planning from the prior N(0, I),
so a prediction is one sharp future among those the context cannot tell apart
rather than their pixel mean (docs/protocol.md, "Dynamics model"). Why it is
here despite the above: a 64x64 frame pins the future down only as far as the
model can read it, and the deterministic model trained by MSE smears the arm
and mugs by step 10 of 20 (results/small/variants/unlimited/dyn_more/).

Either may read the hand target's clipped walk beside each action (DynamicsConfig.hand_walk, the simulated
tabletop's rule, its start estimated from the context frame): the simulator's own bookkeeping of what an
action does, which a cell given the raw actions has to learn to integrate and clip.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..core.nets import ConvTranspose2d


ACTION_SUM_SCALE = 0.1  # 20 actions in [-1, 1] sum to at most 20: scaled to the embedding's range
# the simulated tabletop's hand target: each action moves it by (action[:3] x step) metres, clipped to the box
# (lorel.envs.tabletop HAND_LOW, HAND_HIGH, ACTION_SCALE; kept here so a checkpoint says what it assumed)
WALK_LOW = (-0.3, 0.4, 0.0)
WALK_HIGH = (0.3, 0.8, 0.15)
WALK_STEP = 0.2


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
    # the running sum of the actions so far (x ACTION_SUM_SCALE) read by the recurrent cell beside each action's
    # embedding: the hand's displacement, which the cell otherwise has to integrate itself
    action_sums: bool = False
    # the hand target's clipped walk read by the cell beside each action: the target's start estimated from
    # the context frame (a head on the encoding, trained toward the hand's measured start), then moved by
    # each action's first three values x walk_step and clipped to [walk_low, walk_high] as the simulator does
    hand_walk: bool = False
    walk_low: list[float] = field(default_factory=lambda: list(WALK_LOW))
    walk_high: list[float] = field(default_factory=lambda: list(WALK_HIGH))
    walk_step: float = WALK_STEP
    # StochasticLatentPredictor only: size of z (0 for the deterministic model) and its posterior's conv widths
    latent_dim: int = 0
    posterior_channels: list[int] = field(default_factory=lambda: [32, 64, 64, 64])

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
    hand: Tensor | None = None  # hand_walk models: the target's estimated start, (B or 1, 3) in [0, 1] of the box

    def expand(self, n: int) -> "Context":
        if self.h0.shape[0] == n:
            return self
        if self.h0.shape[0] != 1:
            raise ValueError(f"context of batch {self.h0.shape[0]} cannot serve {n} candidates")
        return Context(self.frame.expand(n, -1, -1, -1), self.h0.expand(n, -1),
                       [s.expand(n, -1, -1, -1) for s in self.skips],
                       None if self.hand is None else self.hand.expand(n, -1))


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
        self.cell = nn.GRUCell(self.cell_input_size(), cfg.hidden)
        if cfg.hand_walk:
            if cfg.action_dim < 3:
                raise ValueError(f"hand_walk reads the first 3 action values; action_dim is {cfg.action_dim}")
            low, high = torch.tensor(cfg.walk_low, dtype=torch.float32), torch.tensor(cfg.walk_high)
            if low.shape != (3,) or high.shape != (3,) or not bool((high > low).all()) or cfg.walk_step <= 0:
                raise ValueError("hand_walk needs walk_low < walk_high (3 values each) and walk_step > 0")
            # an action's move as a fraction of the box, per axis (not a parameter: fixed by the simulator)
            self.register_buffer("walk_scale", cfg.walk_step / (high - low), persistent=False)
            self.hand_head = nn.Linear(cfg.hidden, 3)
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
    def encode(self, frame: Tensor, hand: Tensor | None = None) -> Context:
        """frame: (B, V, 3, H, W) in [0, 1]. ``hand``: a hand_walk model's measured start, (B or 1, 3) world
        position in metres, used instead of the estimate from the frame."""
        b, v, c, h, w = frame.shape
        if v != self.cfg.views or c != 3 or h != self.cfg.image_size or w != self.cfg.image_size:
            raise ValueError(f"dynamics model expects frames (B, {self.cfg.views}, 3, {self.cfg.image_size}, "
                             f"{self.cfg.image_size}), got {tuple(frame.shape)}")
        if hand is not None:  # checked before the encoder runs
            if not self.cfg.hand_walk:
                raise ValueError("a measured hand is for a hand_walk model; this one has no walk")
            if hand.dim() != 2 or hand.shape[1] != 3 or hand.shape[0] not in (1, b) or \
                    not bool(torch.isfinite(hand).all()):
                raise ValueError(f"the measured hand must be 3 finite numbers (metres) a frame, got {hand.tolist()}")
        x = frame.reshape(b, v * 3, h, w).contiguous(memory_format=torch.channels_last)
        feats = []
        y = x * 2 - 1
        for conv in self.enc:
            y = F.relu(conv(y))
            feats.append(y)
        h0 = torch.tanh(self.enc_fc(y.flatten(1)))
        skips = [proj(feats[2 - i]) for i, proj in enumerate(self.skip)]
        if hand is not None:
            start = self.to_box(hand).to(h0.device).expand(b, -1)
        else:
            start = torch.sigmoid(self.hand_head(h0).float()) if self.cfg.hand_walk else None
        return Context(x, h0, skips, start)

    def cell_input_size(self) -> int:
        return self.cfg.action_embed + (self.cfg.action_dim if self.cfg.action_sums else 0) + \
            (3 if self.cfg.hand_walk else 0)

    def hand_walk(self, hand: Tensor, actions: Tensor) -> Tensor:
        """The hand target after each action, (B, T, 3) in [0, 1] of the box, from its start ``hand`` (B or 1, 3):
        moved by each action's first three values (clipped to [-1, 1], as the simulator clips them) and clipped
        to the box at every step. Clipping forgets: once an axis has hit a wall the walk no longer depends on
        the start's error along it."""
        moves = actions[..., :3].float().clamp(-1.0, 1.0) * self.walk_scale
        u, out = hand.float().expand(actions.shape[0], -1), []
        for t in range(actions.shape[1]):
            u = (u + moves[:, t]).clamp(0.0, 1.0)
            out.append(u)
        return torch.stack(out, 1)

    def action_inputs(self, actions: Tensor, hand: Tensor | None = None) -> Tensor:
        """The actions as the recurrent cell reads them: (B, T, cell_input_size()); ``hand`` (the context's
        estimate of the target's start) for a hand_walk model."""
        if actions.dim() != 3 or actions.shape[-1] != self.cfg.action_dim:
            raise ValueError(f"actions must be (B, T, {self.cfg.action_dim}), got {tuple(actions.shape)}")
        emb = self.act(actions)
        if self.cfg.action_sums:
            emb = torch.cat([emb, (actions.cumsum(1) * ACTION_SUM_SCALE).to(emb.dtype)], -1)
        if self.cfg.hand_walk:
            if hand is None:
                raise ValueError("a hand_walk model needs the context's hand estimate (Context.hand)")
            emb = torch.cat([emb, (self.hand_walk(hand, actions) * 2 - 1).to(emb.dtype)], -1)
        return emb

    def cell_inputs(self, actions: Tensor, z: Tensor | None = None, hand: Tensor | None = None) -> Tensor:
        """What the recurrent cell reads at each step: (B, T, input size)."""
        if z is not None:
            raise ValueError("the deterministic dynamics model takes no latent code z")
        return self.action_inputs(actions, hand)

    def to_box(self, positions: Tensor) -> Tensor:
        """World positions (..., 3) in metres -> [0, 1] of the walk's box, clipped to it."""
        low, high = (torch.tensor(v, dtype=torch.float32) for v in (self.cfg.walk_low, self.cfg.walk_high))
        return ((positions.float().cpu() - low) / (high - low)).clamp(0.0, 1.0)

    def from_box(self, u: Tensor) -> Tensor:
        """[0, 1] of the walk's box (..., 3) -> world positions in metres."""
        low, high = (torch.tensor(v, dtype=torch.float32) for v in (self.cfg.walk_low, self.cfg.walk_high))
        return u.float().cpu() * (high - low) + low

    def hand_error(self, ctx: Context, hand_target: Tensor) -> Tensor:
        """Squared error of the context's hand estimate against the measured start (B, 3), in [0, 1] of the
        box (clipped to it), mean over the axes: (B,)."""
        if ctx.hand is None:
            raise ValueError("hand_target is for a hand_walk model")
        if hand_target.shape != ctx.hand.shape:
            raise ValueError(f"hand_target must be {tuple(ctx.hand.shape)}, got {tuple(hand_target.shape)}")
        return (ctx.hand - hand_target.to(ctx.hand).clamp(0.0, 1.0)).pow(2).mean(-1)

    def transition(self, ctx: Context, actions: Tensor, z: Tensor | None = None) -> Tensor:
        """Recurrent states after each action: (B, T, hidden)."""
        emb = self.cell_inputs(actions, z, ctx.hand)
        h, out = ctx.h0, []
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
    def forward(self, frame: Tensor, actions: Tensor, steps: Tensor | list[int] | None = None, **latent):
        """Predicted frames after the given steps (1-based; default all): (B, K, V, 3, H, W)."""
        return self.forward_with(self.decode, frame, actions, steps, **latent)

    def forward_with(self, decode, frame: Tensor, actions: Tensor, steps=None, z: Tensor | None = None,
                     hand_target: Tensor | None = None):
        """``forward`` with ``decode`` as the decoder (DecoderCompiled passes its compiled one). With
        ``hand_target`` (a hand_walk model's training: the measured start, (B, 3) in [0, 1] of the box) the result
        is (frames, the hand estimate's squared error (B,)); the walk itself always starts from the estimate,
        as it does in planning."""
        ctx = self.encode(frame)
        frames = self.rollout(ctx, actions, steps, z, decode)
        return frames if hand_target is None else (frames, self.hand_error(ctx, hand_target))

    def rollout(self, ctx: Context, actions: Tensor, steps=None, z: Tensor | None = None, decode=None) -> Tensor:
        """Predicted frames after the given steps (1-based; default all) from an encoded context, which may have
        batch 1 for every candidate: (B, K, V, 3, H, W)."""
        ctx = ctx.expand(actions.shape[0])
        decode = self.decode if decode is None else decode
        return self._decode_steps(decode, ctx, self.transition(ctx, actions, z), steps)

    @staticmethod
    def _decode_steps(decode, ctx: Context, hs: Tensor, steps) -> Tensor:
        if steps is not None:
            idx = torch.as_tensor(steps, dtype=torch.long, device=hs.device) - 1
            hs = hs.index_select(1, idx)
        return decode(ctx, hs)

    @torch.no_grad()
    def predict_final(self, ctx: Context, actions: Tensor, z: Tensor | None = None) -> Tensor:
        """Only the last frame of each candidate: (B, V, 3, H, W) float32; ctx may have batch 1.

        The planner's path (the same function as ``forward(...)[:, -1]``, written for speed): only the
        last recurrent state is kept, a batch-1 context is broadcast rather than copied per candidate, and
        the output head runs as three passes (cast, sigmoid, lerp) instead of eight, which under bf16
        autocast took longer than the transposed convolutions (docs/protocol.md, "Planner")."""
        n, cb = actions.shape[0], ctx.h0.shape[0]
        if cb not in (1, n):
            raise ValueError(f"context of batch {cb} cannot serve {n} candidates")
        emb = self.cell_inputs(actions, z, ctx.hand)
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

    def forward(self, frame: Tensor, actions: Tensor, steps: Tensor | list[int] | None = None, **latent):
        return self.model.forward_with(self.compiled_decode, frame, actions, steps, **latent)


class StochasticLatentPredictor(LatentRecurrentPredictor):
    """LatentRecurrentPredictor with a latent code z (cfg.latent_dim), one per sequence, read by the
    recurrent cell at every step beside the action (SV2P's time-invariant latent).

    Training: z ~ q(z | context frame, last frame) = N(mu, sigma) by reparameterisation, with KL(q || N(0, I))
    in the loss (lorel.dynamics.train). Use: z ~ N(0, I), drawn by the caller or here. The posterior reads the
    last frame because that is the one the planner's costs score; it sees no actions (the decoder has them)."""

    def __init__(self, cfg: DynamicsConfig):
        if cfg.latent_dim < 1:
            raise ValueError(f"StochasticLatentPredictor needs latent_dim >= 1, got {cfg.latent_dim}")
        if len(cfg.posterior_channels) != 4:
            raise ValueError("posterior_channels needs 4 entries")
        super().__init__(cfg)
        cin, layers = 6 * cfg.views, []
        for c in cfg.posterior_channels:
            layers += [nn.Conv2d(cin, c, 4, 2, 1), nn.ReLU()]
            cin = c
        self.post_enc = nn.Sequential(*layers, nn.Flatten(),
                                      nn.Linear(cin * self.base * self.base, 2 * cfg.latent_dim))
        with torch.no_grad():  # start at the prior (mu ~ 0, log variance ~ 0): KL ~ 0, z noise to learn to read
            self.post_enc[-1].weight.mul_(0.1)
            self.post_enc[-1].bias.zero_()
        self.to(memory_format=torch.channels_last)

    @property
    def latent_dim(self) -> int:
        return self.cfg.latent_dim

    def cell_input_size(self) -> int:
        return super().cell_input_size() + self.cfg.latent_dim

    def cell_inputs(self, actions: Tensor, z: Tensor | None = None, hand: Tensor | None = None) -> Tensor:
        emb = self.action_inputs(actions, hand)
        b, t = actions.shape[:2]
        if z is None:
            z = self.sample_prior(b, device=actions.device)
        if z.dim() != 2 or z.shape[1] != self.cfg.latent_dim or z.shape[0] not in (1, b):
            raise ValueError(f"z must be ({b}, {self.cfg.latent_dim}), got {tuple(z.shape)}")
        return torch.cat([emb, z.to(emb.dtype)[:, None].expand(b, t, -1)], -1)

    def sample_prior(self, n: int, generator: torch.Generator | None = None, device=None) -> Tensor:
        """z ~ N(0, I): (n, latent_dim), from ``generator`` (on the CPU) or torch's global stream."""
        z = torch.randn(n, self.cfg.latent_dim, generator=generator)
        return z.to(device) if device is not None else z

    def posterior(self, frame: Tensor, final: Tensor) -> tuple[Tensor, Tensor]:
        """q(z | frame, final): frames (B, V, 3, H, W) in [0, 1] -> (mu, log variance), each (B, latent_dim)."""
        if frame.shape != final.shape:
            raise ValueError(f"posterior frames differ in shape: {tuple(frame.shape)} vs {tuple(final.shape)}")
        b, v, _, h, w = frame.shape
        x = torch.cat([frame.reshape(b, v * 3, h, w), final.reshape(b, v * 3, h, w)], 1) * 2 - 1
        out = self.post_enc(x.contiguous(memory_format=torch.channels_last)).float()
        mu, logvar = out.chunk(2, -1)
        return mu, logvar.clamp(-10.0, 4.0)

    def forward_with(self, decode, frame: Tensor, actions: Tensor, steps=None, z: Tensor | None = None,
                     final: Tensor | None = None, eps: Tensor | None = None, hand_target: Tensor | None = None):
        """As the base class; with ``final`` (the true last frame, (B, V, 3, H, W)) z is drawn from the
        posterior as mu + sigma * eps (``eps`` (B, latent_dim), default zeros: the posterior mean) and the
        result is (frames, KL per sequence (B,)), with ``hand_target`` (frames, KL, hand error). Without it z is
        ``z`` or a draw from the prior."""
        if final is None:
            return super().forward_with(decode, frame, actions, steps, z, hand_target)
        if z is not None:
            raise ValueError("give either z or final, not both")
        mu, logvar = self.posterior(frame, final)
        std = torch.exp(0.5 * logvar)
        z = mu + std * (eps.to(mu) if eps is not None else torch.zeros_like(mu))
        kl = 0.5 * (mu.pow(2) + std.pow(2) - logvar - 1).sum(-1)
        ctx = self.encode(frame)
        out = self.rollout(ctx, actions, steps, z, decode), kl
        return out if hand_target is None else out + (self.hand_error(ctx, hand_target),)


MODEL_CLASSES = {"LatentRecurrentPredictor": LatentRecurrentPredictor,
                 "StochasticLatentPredictor": StochasticLatentPredictor}


def model_for(cfg: DynamicsConfig) -> LatentRecurrentPredictor:
    """The class a config asks for: a latent code makes it stochastic."""
    return StochasticLatentPredictor(cfg) if cfg.latent_dim else LatentRecurrentPredictor(cfg)
