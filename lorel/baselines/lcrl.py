"""LCRL: offline language-conditioned Q-learning, Q(s0, s_t, l, a_t), with a sampled-action max.

Rewards come only from the labels: 1 at the last transition of an episode for
its own instruction (the labelled final state), 0 everywhere else, and the
episode ends there (done). To make Q depend on the instruction, a share of each
batch is relabelled with an instruction of another episode that does not label
this one, which never earns reward (the negatives). The TD target
r + gamma * (1 - done) * max_a' Q_target(s0, s_{t+1}, l, a') takes the max over
uniformly sampled actions (the action space is a 5-D box; the data's random
policy covers it evenly); the target network follows by Polyak averaging.

Q is a logit: rewards are 0/1 and gamma < 1, so every value lies in [0, 1] and
the loss is binary cross-entropy against the (soft) TD target, as in QT-Opt.
Terminal transitions are oversampled (terminal_fraction) so the only reward
signal is not 1 sample in 20.
"""

from __future__ import annotations

import contextlib
import copy
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from .common import BaselineError, CommonConfig, LabelledTransitions, Policy, pick_text_negatives
from .lcbc import fixed_pairs
from .loop import train_loop
from .nets import QNet


@dataclass
class LCRLConfig(CommonConfig):
    gamma: float = 0.9
    tau: float = 0.005  # Polyak rate of the target network, every step
    target_samples: int = 64  # sampled actions in max_a' of the TD target
    neg_fraction: float = 0.5  # share of a batch relabelled with another episode's instruction
    terminal_fraction: float = 0.25  # share of a batch drawn at the last transition
    action_embed: int = 64
    # acting (stored so a checkpoint acts the same everywhere)
    act_samples: int = 256
    act_elite_frac: float = 0.1
    act_refine: bool = True  # one CEM-style refit on the elites, then sample again
    act_seed: int = 0

    def check(self) -> None:
        super().check()
        if not 0.0 <= self.gamma < 1.0:
            raise BaselineError(f"gamma must be in [0, 1), got {self.gamma}")
        if not 0.0 < self.tau <= 1.0:
            raise BaselineError(f"tau must be in (0, 1], got {self.tau}")
        if self.target_samples < 1 or self.act_samples < 1:
            raise BaselineError("target_samples and act_samples must be >= 1")
        for name in ("neg_fraction", "terminal_fraction"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise BaselineError(f"{name} must be in [0, 1]")


def uniform_actions(n: int, k: int, action_dim: int, g: torch.Generator) -> torch.Tensor:
    return torch.rand(n, k, action_dim, generator=g) * 2 - 1


@torch.no_grad()
def sampled_max(qnet, feats: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """max over the K actions of each state of sigmoid(Q): feats (B, W), actions (B, K, A) -> (B,)."""
    return torch.sigmoid(qnet.q_logits(feats, actions)).max(dim=1).values


@torch.no_grad()
def td_targets(target_net, s0: torch.Tensor, s1: torch.Tensor, text: torch.Tensor, reward: torch.Tensor,
               done: torch.Tensor, gamma: float, num_samples: int, g: torch.Generator
               ) -> tuple[torch.Tensor, torch.Tensor]:
    """r + gamma (1 - done) max_k Q_target(s0, s1, l, a_k), a_k ~ U[-1, 1]^A; returns (targets, the a_k)."""
    feats = target_net.features(s0, s1, text)
    actions = uniform_actions(s1.shape[0], num_samples, target_net.action_dim, g).to(feats.device)
    return reward + gamma * (1.0 - done) * sampled_max(target_net, feats, actions), actions


class LCRL:
    method = "lcrl"
    train_fields = ["train_loss", "q_mean", "target_mean"]
    val_fields = ["td_bce", "q_final_own", "q_final_neg", "final_acc", "v0_own", "v0_neg", "v0_acc"]
    panels = [("TD loss (BCE to the target)", ["train_loss", "val_td_bce"]),
              ("Q = sigmoid(logit)", ["q_mean", "target_mean", "val_q_final_own", "val_q_final_neg",
                                      "val_v0_own", "val_v0_neg"]),
              ("held-out: own label ranked above another", ["val_final_acc", "val_v0_acc"])]
    select, select_mode = "td_bce", "min"

    amp = staticmethod(contextlib.nullcontext)  # the loop sets the run's autocast (lorel.core.loop)

    def __init__(self, cfg: LCRLConfig, data: LabelledTransitions, device: torch.device):
        self.cfg, self.data, self.device = cfg, data, device
        if len(data.texts) < 2:
            raise BaselineError(f"{data.snap.path}: LCRL needs at least two different instructions for its "
                                f"negatives; the usable labels have {len(data.texts)}")
        self.model = QNet(text_dim=data.text_emb.shape[1], action_dim=data.action_dim, views=data.views,
                          image_size=data.height, latent=cfg.latent, fc_width=cfg.fc_width, fc_layers=cfg.fc_layers,
                          head_width=cfg.head_width, head_layers=cfg.head_layers, conv_width=cfg.conv_width,
                          action_embed=cfg.action_embed).to(device)
        self.target = copy.deepcopy(self.model).eval()
        for p in self.target.parameters():
            p.requires_grad_(False)
        self.opt = torch.optim.Adam(self.model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        # Fixed held-out sets per split: (row, t) pairs, half relabelled; and every held-out row's last transition.
        self.last = data.steps_per_episode - 1
        self.eval_sets = {}
        for split in ("val", "test"):
            g = torch.Generator().manual_seed(cfg.split_seed + 2)
            rows = data.rows[split]
            if not len(rows):
                continue
            vr, vt = fixed_pairs(data, rows, cfg.val_samples, cfg.split_seed + 1)
            pool = np.arange(len(data.row_ep))  # negatives may take any instruction of the snapshot
            neg_text, ok = pick_text_negatives(data, vr, g, pool)
            neg = (torch.rand(len(vr), generator=g).numpy() < 0.5) & ok
            fr = rows[:cfg.val_samples]
            fneg, fok = pick_text_negatives(data, fr, g, pool)
            self.eval_sets[split] = (dict(rows=vr, t=vt, text=np.where(neg, neg_text, data.row_text[vr]), neg=neg),
                                     dict(rows=fr[fok], neg_text=fneg[fok]))

    def sample(self, g: torch.Generator) -> dict:
        """One training batch: (row, t) and the instruction (own, or a negative where neg)."""
        d, cfg = self.data, self.cfg
        b = cfg.batch_size
        rows = d.train_rows[torch.randint(len(d.train_rows), (b,), generator=g).numpy()]
        t = torch.randint(d.steps_per_episode, (b,), generator=g).numpy()
        t[: int(round(b * cfg.terminal_fraction))] = self.last
        neg = torch.rand(b, generator=g).numpy() < cfg.neg_fraction
        cand, ok = pick_text_negatives(d, rows, g, d.train_rows)
        neg &= ok
        return dict(rows=rows, t=t, text=np.where(neg, cand, d.row_text[rows]), neg=neg)

    def td_loss(self, rows, t, text, neg, g: torch.Generator, net=None
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(BCE loss, Q values, targets) of a set of transitions; targets from the target network."""
        done = t == self.last
        reward = done & ~neg
        b = self.data.batch(rows, t, text, next_frame=True, device=self.device)
        as_t = lambda x: torch.from_numpy(x.astype(np.float32)).to(self.device)  # noqa: E731
        target, _ = td_targets(self.target, b["s0"], b["s1"], b["text"], as_t(reward), as_t(done), self.cfg.gamma,
                               self.cfg.target_samples, g)
        logits = (net or self.model)(b["s0"], b["s"], b["text"], b["a"])
        return F.binary_cross_entropy_with_logits(logits, target), torch.sigmoid(logits), target

    def train_step(self, net, step: int, rng) -> dict:
        g = rng.torch
        s = self.sample(g)
        with self.amp():
            loss, q, target = self.td_loss(s["rows"], s["t"], s["text"], s["neg"], g, net)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.grad_clip)
        self.opt.step()
        self.polyak()
        return {"train_loss": loss.item(), "q_mean": q.mean().item(), "target_mean": target.mean().item()}

    @torch.no_grad()
    def polyak(self) -> None:
        for pt, p in zip(self.target.parameters(), self.model.parameters()):
            pt.lerp_(p, self.cfg.tau)

    @torch.no_grad()
    def start_values(self, rows: np.ndarray, text: np.ndarray, g: torch.Generator) -> torch.Tensor:
        """max over sampled actions of Q(s0, s0, l, a): how much the net expects l to be reachable from the start."""
        b = self.data.batch(rows, np.zeros_like(rows), text, device=self.device)
        feats = self.model.features(b["s0"], b["s"], b["text"])
        acts = uniform_actions(len(rows), self.cfg.act_samples, self.data.action_dim, g).to(self.device)
        return sampled_max(self.model, feats, acts)

    @torch.no_grad()
    def validate(self, split: str = "val") -> dict:
        if split not in self.eval_sets:
            return {}
        self.model.eval()
        g = torch.Generator().manual_seed(self.cfg.split_seed + 3)
        v, f = self.eval_sets[split]
        n, bce = len(v["rows"]), 0.0
        for i in range(0, n, 256):
            sl = slice(i, i + 256)
            loss, _, _ = self.td_loss(v["rows"][sl], v["t"][sl], v["text"][sl], v["neg"][sl], g)
            bce += loss.item() * len(v["rows"][sl])
        out = {"td_bce": bce / max(n, 1)}
        if len(f["rows"]):
            d, last = self.data, np.full(len(f["rows"]), self.last)
            own, other, v_own, v_neg = [], [], [], []
            for i in range(0, len(f["rows"]), 256):
                r, nt, lt = f["rows"][i:i + 256], f["neg_text"][i:i + 256], last[i:i + 256]
                for text, acc in ((d.row_text[r], own), (nt, other)):
                    b = d.batch(r, lt, text, device=self.device)
                    acc.append(torch.sigmoid(self.model(b["s0"], b["s"], b["text"], b["a"])))
                v_own.append(self.start_values(r, d.row_text[r], torch.Generator().manual_seed(5)))
                v_neg.append(self.start_values(r, nt, torch.Generator().manual_seed(5)))
            own, other, v_own, v_neg = (torch.cat(x) for x in (own, other, v_own, v_neg))
            out.update(q_final_own=own.mean().item(), q_final_neg=other.mean().item(),
                       final_acc=(own > other).float().mean().item(),
                       v0_own=v_own.mean().item(), v0_neg=v_neg.mean().item(),
                       v0_acc=(v_own > v_neg).float().mean().item())
        return out

    def reference(self) -> dict:
        c = self.cfg
        # With a perfect Q, the value of the own instruction at step t of a successful episode is gamma^(T-1-t).
        return {"gamma": c.gamma, "value_at_start_if_reached_at_end": c.gamma ** self.last}

    @staticmethod
    def reference_lines(reference: dict) -> dict:
        return {}

    def extra_state(self) -> dict:
        return {"target": {k: v.detach().cpu().clone() for k, v in self.target.state_dict().items()}}

    def load_extra_state(self, state: dict) -> None:
        if "target" not in state:
            raise BaselineError("LCRL train state has no target network; cannot resume exactly")
        self.target.load_state_dict(state["target"])


def train_lcrl(cfg: LCRLConfig, resume: bool | None = None, text_encoder=None, keep_model: bool = False) -> dict:
    return train_loop(cfg, LCRL, resume, text_encoder, keep_model)


class LCRLPolicy(Policy):
    """argmax over sampled actions of Q(s0, s, l, a), with one optional CEM-style refit.

    Every row of a batch scores the same seeded action samples (and the refit uses
    the same seeded noise, scaled per row), so act() is deterministic and a row's
    action does not depend on the rest of the batch.
    """

    method = "lcrl"

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        tr = self.config.get("train", {})
        self.samples = int(tr.get("act_samples", 256))
        self.elite_frac = float(tr.get("act_elite_frac", 0.1))
        self.refine = bool(tr.get("act_refine", True))
        self.seed = int(tr.get("act_seed", 0))

    @torch.no_grad()
    def q_values(self, s0, s, text_emb, actions) -> np.ndarray:
        """sigmoid(Q) of actions (B, K, A) at each state: (B, K); for inspection and tests."""
        s0_t, s_t, text = self._inputs(s0, s, text_emb)
        feats = self.model.features(s0_t, s_t, text)
        a = torch.tensor(np.array(actions, np.float32), device=self.device)
        return torch.sigmoid(self.model.q_logits(feats, a)).cpu().numpy()

    @torch.no_grad()
    def act(self, s0, s, text_emb, seed: int | None = None) -> np.ndarray:
        s0_t, s_t, text = self._inputs(s0, s, text_emb)
        b, k, a_dim = s_t.shape[0], self.samples, self.action_dim
        g = torch.Generator().manual_seed(self.seed if seed is None else seed)
        feats = self.model.features(s0_t, s_t, text)
        acts = (torch.rand(k, a_dim, generator=g) * 2 - 1).to(self.device).expand(b, k, a_dim)
        q = self.model.q_logits(feats, acts)
        if self.refine:
            n_elite = max(2, int(round(k * self.elite_frac)))
            elite = torch.gather(acts, 1, q.topk(n_elite, dim=1).indices.unsqueeze(-1).expand(b, n_elite, a_dim))
            mu, std = elite.mean(1, keepdim=True), elite.std(1, keepdim=True).clamp_min(0.05)
            eps = torch.randn(k, a_dim, generator=g).to(self.device)
            acts2 = (mu + std * eps).clamp(-1.0, 1.0)
            acts = torch.cat([acts, acts2], dim=1)
            q = torch.cat([q, self.model.q_logits(feats, acts2)], dim=1)
        best = q.argmax(dim=1)
        return acts[torch.arange(b, device=acts.device), best].cpu().numpy().astype(np.float32)
