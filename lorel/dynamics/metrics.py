"""Per-horizon image metrics of a predictor against copy-the-first-frame."""

from __future__ import annotations

import numpy as np
import torch
from kornia.metrics import ssim as _kornia_ssim

from ..core.images import to_float_images as to_float_frames
from .data import EpisodeTensors


def psnr(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Per-image PSNR in dB for (..., 3, H, W) tensors in [0, 1]; mean over the trailing 3 dims."""
    mse = (pred - target).pow(2).flatten(-3).mean(-1).clamp_min(1e-10)
    return -10.0 * torch.log10(mse)


def ssim(pred: torch.Tensor, target: torch.Tensor, window: int = 11) -> torch.Tensor:
    """Per-image SSIM (Gaussian window 11, sigma 1.5) for (..., 3, H, W) in [0, 1]."""
    lead = pred.shape[:-3]
    p = pred.reshape(-1, *pred.shape[-3:])
    t = target.reshape(-1, *target.shape[-3:])
    return _kornia_ssim(p, t, window, padding="valid").flatten(1).mean(1).reshape(lead)


@torch.no_grad()
def evaluate_horizons(model, data: EpisodeTensors, batch_size: int = 32, device: str | torch.device = "cpu",
                      with_ssim: bool = True, posterior: bool = False) -> dict:
    """Mean PSNR/SSIM per predicted step for the model and the copy baseline (lists of length T).

    A stochastic model (StochasticLatentPredictor) predicts from one draw of z from its prior (torch's global
    stream); with ``posterior`` from its posterior mean given the true last frame instead, and the result
    also holds ``kl``, the mean KL(q || prior) in nats per sequence."""
    model.eval()
    if posterior and not getattr(model, "latent_dim", 0):
        raise ValueError("posterior metrics need a stochastic dynamics model")
    sums = {k: torch.zeros(data.steps, dtype=torch.float64) for k in
            ("psnr", "ssim", "copy_psnr", "copy_ssim", "mse", "copy_mse")}
    n, kl = 0, 0.0
    for start in range(0, len(data), batch_size):
        rows = torch.arange(start, min(start + batch_size, len(data)))
        ctx, actions, targets = data.batch(rows, device)
        tgt = to_float_frames(targets)
        if posterior:
            pred, kls = model(ctx, actions, final=tgt[:, -1])
            kl += float(kls.sum())
        else:
            pred = model(ctx, actions)  # (B, T, V, 3, H, W)
        copy = ctx.unsqueeze(1).expand_as(tgt)
        # metrics per view, then averaged over views: (B, T)
        sums["psnr"] += psnr(pred, tgt).mean(-1).sum(0).double().cpu()
        sums["copy_psnr"] += psnr(copy, tgt).mean(-1).sum(0).double().cpu()
        sums["mse"] += (pred - tgt).pow(2).flatten(2).mean(-1).sum(0).double().cpu()
        sums["copy_mse"] += (copy - tgt).pow(2).flatten(2).mean(-1).sum(0).double().cpu()
        if with_ssim:
            sums["ssim"] += ssim(pred, tgt).mean(-1).sum(0).double().cpu()
            sums["copy_ssim"] += ssim(copy, tgt).mean(-1).sum(0).double().cpu()
        n += len(rows)
    out = {k: (v / max(n, 1)).tolist() for k, v in sums.items()}
    if not with_ssim:
        out.pop("ssim"), out.pop("copy_ssim")
    out["episodes"] = n
    if posterior:
        out["kl"] = kl / max(n, 1)
    out["horizon"] = list(range(1, data.steps + 1))
    return out


def summary_line(m: dict) -> str:
    p, c = np.asarray(m["psnr"]), np.asarray(m["copy_psnr"])
    return (f"PSNR model {p.mean():.2f} dB vs copy {c.mean():.2f} dB (mean over horizons); "
            f"beats copy at {int((p > c).sum())}/{len(p)} horizons")
