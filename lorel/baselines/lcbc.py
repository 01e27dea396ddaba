"""LCBC: language-conditioned behaviour cloning, pi(s0, s_t, l) -> a_t by MSE to the data's actions.

On random-policy data a_t is independent of (s0, s_t); only the label, which
describes where the episode ended, says anything about it. So the reachable
held-out MSE is only a little below that of always predicting the mean action,
and the config records both constant-predictor numbers to read it against.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import numpy as np
import torch

from .common import CommonConfig, LabelledTransitions, Policy
from .loop import train_loop
from .nets import BCNet


@dataclass
class LCBCConfig(CommonConfig):
    pass


def fixed_pairs(data: LabelledTransitions, rows: np.ndarray, limit: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Every (row, t) of ``rows`` if at most ``limit``, else a seeded sample of ``limit`` of them."""
    steps = data.steps_per_episode
    total = len(rows) * steps
    flat = np.arange(total) if total <= limit else np.sort(np.random.default_rng(seed).choice(total, limit, False))
    return rows[flat // steps], flat % steps


class LCBC:
    method = "lcbc"
    train_fields = ["train_mse"]
    val_fields = ["mse"]
    panels = [("MSE to the data's actions", ["train_mse", "val_mse"]),
              ("held-out MSE and constant predictors", ["val_mse"])]
    select, select_mode = "mse", "min"

    amp = staticmethod(contextlib.nullcontext)  # the loop sets the run's autocast (lorel.core.loop)

    def __init__(self, cfg: LCBCConfig, data: LabelledTransitions, device: torch.device):
        self.cfg, self.data, self.device = cfg, data, device
        self.model = BCNet(text_dim=data.text_emb.shape[1], action_dim=data.action_dim, views=data.views,
                           image_size=data.height, latent=cfg.latent, fc_width=cfg.fc_width, fc_layers=cfg.fc_layers,
                           head_width=cfg.head_width, head_layers=cfg.head_layers,
                           conv_width=cfg.conv_width).to(device)
        self.opt = torch.optim.Adam(self.model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.eval_sets = {s: fixed_pairs(data, data.rows[s], cfg.val_samples, cfg.split_seed + 1)
                          for s in ("val", "test")}
        self.val_rows, self.val_t = self.eval_sets["val"]

    def train_step(self, net, step: int, rng) -> dict:
        d, cfg, g = self.data, self.cfg, rng.torch
        rows = d.train_rows[torch.randint(len(d.train_rows), (cfg.batch_size,), generator=g).numpy()]
        t = torch.randint(d.steps_per_episode, (cfg.batch_size,), generator=g).numpy()
        b = d.batch(rows, t, device=self.device)
        with self.amp():
            loss = (net(b["s0"], b["s"], b["text"]).float() - b["a"]).pow(2).mean()
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), cfg.grad_clip)
        self.opt.step()
        return {"train_mse": loss.item()}

    @torch.no_grad()
    def validate(self, split: str = "val") -> dict:
        rows, ts = self.eval_sets[split]
        if not len(rows):
            return {}
        self.model.eval()
        se, n = 0.0, 0
        for i in range(0, len(rows), 256):
            b = self.data.batch(rows[i:i + 256], ts[i:i + 256], device=self.device)
            se += (self.model(b["s0"], b["s"], b["text"]) - b["a"]).pow(2).mean(1).sum().item()
            n += len(b["a"])
        return {"mse": se / max(n, 1)}

    def reference(self) -> dict:
        d = self.data
        train_a = np.asarray(d.actions[d.train_eps], np.float64).reshape(-1, d.action_dim)
        mean = train_a.mean(0)
        if not len(self.val_rows):
            return {"train_mean_action": mean.round(4).tolist()}
        val_a = np.asarray(d.actions[d.row_ep[self.val_rows], self.val_t], np.float64)
        return {"train_mean_action": mean.round(4).tolist(),
                "val_mse_zero_action": float((val_a ** 2).mean()),
                "val_mse_mean_action": float(((val_a - mean) ** 2).mean())}

    @staticmethod
    def reference_lines(reference: dict) -> dict:
        return {k.replace("val_mse_", "predict "): v for k, v in reference.items() if k.startswith("val_mse_")}

    def extra_state(self) -> dict:
        return {}

    def load_extra_state(self, state: dict) -> None:
        pass


def train_lcbc(cfg: LCBCConfig, resume: bool | None = None, text_encoder=None, keep_model: bool = False) -> dict:
    return train_loop(cfg, LCBC, resume, text_encoder, keep_model)


class LCBCPolicy(Policy):
    """The cloned policy: one forward pass per batch, no sampling, so it is deterministic."""

    method = "lcbc"

    @torch.no_grad()
    def act(self, s0, s, text_emb) -> np.ndarray:
        s0_t, s_t, text = self._inputs(s0, s, text_emb)
        a = self.model(s0_t, s_t, text)
        return a.clamp(-1.0, 1.0).cpu().numpy().astype(np.float32)
