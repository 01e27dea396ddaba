"""`lorel dynamics report`: held-out PSNR/SSIM per horizon vs copy-the-first-frame, and a frame strip."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from ..data.snapshot import Snapshot
from .checkpoint import load_dynamics
from ..core.atomic import atomic_path, atomic_write_text
from ..core.images import to_float_images as to_float_frames
from ..core.split import recorded_split
from .data import EpisodeTensors
from .metrics import evaluate_horizons, summary_line


def held_out_indices(ckpt_cfg: dict, snap: Snapshot) -> tuple[np.ndarray, str]:
    """The checkpoint's test episodes if it was trained on this snapshot (its validation episodes for an older
    checkpoint without a test split), else every episode."""
    if ckpt_cfg["snapshot"].get("content_hash") == snap.content_hash:
        split = recorded_split(ckpt_cfg["split"], len(snap))
        if len(split.test):
            return split.test, "test split of the training snapshot"
        if len(split.val):
            return split.val, "validation split of the training snapshot (the checkpoint has no test split)"
        raise ValueError(f"{snap.path}: the checkpoint was trained on every episode of this snapshot; "
                         "give another snapshot for a held-out report")
    return np.arange(len(snap)), "every episode of a snapshot the model was not trained on"


def save_strip(model, data: EpisodeTensors, out_png: Path, episodes: int = 4, steps=(1, 5, 10, 15, 20),
               device="cpu") -> None:
    """Rows per episode: true frames over predicted frames at the given steps (first view)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    k = min(episodes, len(data))
    steps = [s for s in steps if s <= data.steps]
    ctx, actions, targets = data.batch(torch.arange(k), device)
    with torch.no_grad():
        pred = model(ctx, actions, steps).cpu()
    tgt = to_float_frames(targets[:, [s - 1 for s in steps]]).cpu()
    ncol = len(steps) + 1
    fig, axes = plt.subplots(2 * k, ncol, figsize=(1.3 * ncol, 1.35 * 2 * k))
    axes = np.atleast_2d(axes)

    def show(ax, img, title=None):
        ax.imshow(img.permute(1, 2, 0).clamp(0, 1).numpy())
        ax.set_xticks([]), ax.set_yticks([])
        if title:
            ax.set_title(title, fontsize=7)

    for e in range(k):
        show(axes[2 * e, 0], ctx[e, 0].cpu(), "context" if e == 0 else None)
        axes[2 * e, 0].set_ylabel(f"ep {int(data.indices[e])}\ntrue", fontsize=7)
        axes[2 * e + 1, 0].axis("off")
        axes[2 * e + 1, 0].text(0.5, 0.5, "predicted", ha="center", va="center", fontsize=7)
        for j, s in enumerate(steps):
            show(axes[2 * e, j + 1], tgt[e, j, 0], f"t={s}" if e == 0 else None)
            show(axes[2 * e + 1, j + 1], pred[e, j, 0])
    fig.tight_layout(pad=0.2)
    from PIL import Image

    with atomic_path(out_png) as tmp:
        fig.savefig(tmp, dpi=80)
        plt.close(fig)
        Image.open(tmp).convert("RGB").quantize(256).save(tmp, optimize=True)  # a third of the size, same look


def hand_start_errors(model, data: EpisodeTensors, snap: Snapshot, device="cpu") -> dict:
    """A hand_walk model's estimate of the hand's start from each context frame against the measured one
    (forward kinematics of the episode's first state): RMS error per axis in cm."""
    from ..envs.tabletop import hand_positions

    true = torch.from_numpy(hand_positions(snap.states[data.indices, 0], snap.mug_slides)).float()
    with torch.no_grad():
        est = torch.cat([model.encode(data.batch(rows, device)[0]).hand.cpu()
                         for rows in torch.arange(len(data)).split(32)])
    err = (model.from_box(est) - true) * 100
    return {"episodes": len(data), "start_rms_cm": [round(float(x), 3) for x in err.pow(2).mean(0).sqrt()],
            "start_error": "the estimate from the context frame against forward kinematics of the first state"}


def run_report(checkpoint: str, out: str, snapshot: str | None = None, max_episodes: int = 200,
               strip_episodes: int = 4, device: str = "cpu") -> dict:
    loaded = load_dynamics(checkpoint, device)
    cfg = loaded.config
    snap = Snapshot(snapshot or cfg["snapshot"]["path"])
    idx, which = held_out_indices(cfg, snap)
    idx = idx[:max_episodes]
    data = EpisodeTensors(snap, idx)
    stochastic = getattr(loaded.model, "latent_dim", 0) > 0
    with torch.random.fork_rng(devices=[]):  # a stochastic model's prior draws: the same report every run
        torch.manual_seed(0)
        m = evaluate_horizons(loaded.model, data, batch_size=32, device=device)
        if stochastic:
            post = evaluate_horizons(loaded.model, data, batch_size=32, device=device, with_ssim=False,
                                     posterior=True)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rows = [{"horizon": h, "psnr": m["psnr"][i], "copy_psnr": m["copy_psnr"][i], "ssim": m["ssim"][i],
             "copy_ssim": m["copy_ssim"][i]} for i, h in enumerate(m["horizon"])]
    report = {
        "checkpoint": str(loaded.path), "model_version": loaded.version, "snapshot": str(snap.path),
        "snapshot_hash": snap.content_hash, "step": cfg["step"], "held_out": which, "episodes": m["episodes"],
        "psnr_mean": float(np.mean(m["psnr"])), "copy_psnr_mean": float(np.mean(m["copy_psnr"])),
        "ssim_mean": float(np.mean(m["ssim"])), "copy_ssim_mean": float(np.mean(m["copy_ssim"])),
        "beats_copy_psnr_at_every_horizon": bool(all(r["psnr"] > r["copy_psnr"] for r in rows)),
        "per_horizon": rows, "summary": summary_line(m),
    }
    if stochastic:  # the figures above are of one draw of z from the prior, as the planner sees it
        report["latent"] = {"dim": loaded.model.latent_dim, "metrics_above": "one prior draw per episode",
                            "posterior_mean_psnr_mean": float(np.mean(post["psnr"])),
                            "posterior_mean_psnr": [round(x, 3) for x in post["psnr"]],
                            "kl_mean": post["kl"]}
        report["summary"] += (f"; z from the posterior mean (which saw the last frame): "
                              f"{report['latent']['posterior_mean_psnr_mean']:.2f} dB, KL {post['kl']:.2f} nats")
    if loaded.model.cfg.hand_walk and isinstance(snap.mug_slides, str):
        report["hand_walk"] = hand_start_errors(loaded.model, data, snap, device)
        report["summary"] += ("; hand start estimated within " +
                              "/".join(f"{x:.1f}" for x in report["hand_walk"]["start_rms_cm"]) + " cm (x/y/z RMS)")
    lines = ["| horizon | PSNR model | PSNR copy | SSIM model | SSIM copy |", "|---|---|---|---|---|"]
    lines += [f"| {r['horizon']} | {r['psnr']:.2f} | {r['copy_psnr']:.2f} | {r['ssim']:.4f} | {r['copy_ssim']:.4f} |"
              for r in rows]
    lines.append(f"| mean | {report['psnr_mean']:.2f} | {report['copy_psnr_mean']:.2f} | "
                 f"{report['ssim_mean']:.4f} | {report['copy_ssim_mean']:.4f} |")
    table = "\n".join(lines) + "\n"
    for name, text in (("report.json", json.dumps(report, indent=2)), ("table.md", table)):
        atomic_write_text(out / name, text)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        save_strip(loaded.model, data, out / "strip.png", episodes=strip_episodes, device=device)
    report["table"] = table
    return report
