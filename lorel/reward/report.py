"""Reward quality report on held-out episodes (and, in simulation, fresh random episodes).

* held-out pairs (positive, flipped, different-instruction negative per label row):
  accuracy / precision / recall at 0.5, ROC AUC, accuracy per kind;
* for each of the six evaluation instructions, every held-out transition (s0, sT)
  ranked by R(s0, sT, l): top and bottom as an image grid (the paper's ranking
  figures), with AUC against the simulator's success check where states exist;
* fresh random episodes: how often R(s0, sT, l) > 0.5 agrees with the procedural
  label of the episode, and with the success check of each evaluation task;
* with ``predicted_frames`` (a dynamics checkpoint): the held-out pairs and the six rankings again with each
  episode's last frame replaced by the model's prediction of it (lorel.reward.predicted), the frames a planner
  shows the reward; the gap to the real-frame figures is what planning through that model costs the reward.
"""

from __future__ import annotations

import csv
import json
import os
import textwrap
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ..core.atomic import atomic_write_text, save_figure
from ..core.checkpoint import trained_scene
from ..core.split import recorded_split
from ..envs import TASKS
from .predicted import predicted_finals, put_predicted
from .sampler import KIND_NAMES, RewardData, eval_pairs, gather_frames, open_snapshot
from .scorer import RewardScorer, load_reward
from .train import binary_metrics, roc_auc


def roc_curve(scores: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    order = np.argsort(-scores, kind="mergesort")
    y = np.asarray(labels, bool)[order]
    tpr = np.r_[0, np.cumsum(y) / max(1, y.sum())]
    fpr = np.r_[0, np.cumsum(~y) / max(1, (~y).sum())]
    return fpr, tpr


def _score_pairs(scorer: RewardScorer, frames, batch, emb_table: torch.Tensor, chunk: int = 256,
                 predicted: np.ndarray | None = None) -> np.ndarray:
    """R of each pair; ``predicted`` (N, V, H, W, 3): every episode's last frame is taken from it instead."""
    out = []
    last = frames.shape[2] - 1
    for i in range(0, len(batch), chunk):
        b = batch.subset(slice(i, i + chunk))
        s0, s = gather_frames(frames, b)
        if predicted is not None:
            put_predicted(s0, s, b, predicted, last)
        out.append(scorer.score(s0, s, emb_table[torch.from_numpy(b.instruction)]).cpu().numpy())
    return np.concatenate(out) if out else np.zeros(0)


def _safe(x: float) -> float | None:
    return None if x is None or not np.isfinite(x) else round(float(x), 4)


def _tile(views: np.ndarray) -> np.ndarray:
    """(V, H, W, 3) -> (H, V*W, 3)."""
    return np.concatenate(list(views), axis=1)


def ranking_grid(path: Path, instruction: str, s0: np.ndarray, sT: np.ndarray, scores: np.ndarray,
                 captions: list[str], top: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    order = np.argsort(-scores, kind="stable")
    k = min(top, len(order))
    picks = [("top", order[:k]), ("bottom", order[::-1][:k])]
    fig, axes = plt.subplots(2, k, figsize=(2.3 * k, 5.0), squeeze=False)
    for r, (name, idx) in enumerate(picks):
        for c in range(k):
            ax = axes[r, c]
            ax.axis("off")
            if c >= len(idx):
                continue
            e = idx[c]
            pad = np.full((s0.shape[2], 2, 3), 255, np.uint8)
            ax.imshow(np.concatenate([_tile(s0[e]), pad, _tile(sT[e])], axis=1))
            rank = c + 1 if name == "top" else len(order) - c
            ax.set_title(f"#{rank}  R={scores[e]:.2f}\n" + "\n".join(textwrap.wrap(captions[e], 26)[:3]),
                         fontsize=6.5)
        axes[r, 0].text(-0.08, 0.5, name, transform=axes[r, 0].transAxes, rotation=90, va="center", fontsize=9)
    fig.suptitle(f"'{instruction}': held-out transitions (s0 | sT) ranked by R", fontsize=10)
    fig.tight_layout()
    save_figure(fig, path, dpi=75)


def _plot_roc(path: Path, curves: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.2, 4))
    for name, (fpr, tpr, auc) in curves.items():
        ax.plot(fpr, tpr, label=f"{name} (AUC {auc:.3f})")
    ax.plot([0, 1], [0, 1], "k:", lw=0.8)
    ax.set_xlabel("false positive rate")
    ax.set_ylabel("true positive rate")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    save_figure(fig, path)


def _fresh_episodes(n: int, seed: int, cameras, image_size: int, steps: int, progress: bool,
                    mug_slides: str | None = None):
    """First/last frames and states of new random-policy episodes (seeds outside any collection range), in the
    scene variant ``mug_slides`` (default: the scene's default)."""
    from ..data.collect import rollout_random
    from ..envs import DEFAULT_MUG_SLIDES, LorelTabletopEnv

    env = LorelTabletopEnv(image_size=image_size, cameras=tuple(cameras), max_episode_steps=steps,
                           mug_slides=mug_slides or DEFAULT_MUG_SLIDES)
    s0, sT, st0, stT, labels = [], [], [], [], []
    try:
        for i in tqdm(range(n), desc="fresh episodes", disable=not progress):
            ep = rollout_random(env, seed + i, steps)
            frames = ep.stacked_frames()  # (V, T, H, W, 3)
            s0.append(frames[:, 0])
            sT.append(frames[:, -1])
            st0.append(ep.states[0])
            stT.append(ep.states[-1])
            labels.append(ep.metadata["procedural_label"])
    finally:
        env.close()
    return np.stack(s0), np.stack(sT), np.stack(st0), np.stack(stT), labels


def _held_out_figures(scores: np.ndarray, ev) -> dict:
    m = binary_metrics(torch.logit(torch.from_numpy(scores).clamp(1e-6, 1 - 1e-6)), torch.from_numpy(ev.label),
                       torch.from_numpy(ev.kind))
    return {"pairs": len(ev), **{k: _safe(v) for k, v in m.items()}, "roc_auc": _safe(roc_auc(scores, ev.label))}


def reward_report(checkpoint: str | os.PathLike, out: str | os.PathLike, *, snapshot: str | None = None,
                  fresh_episodes: int = 200, fresh_seed: int = 900_000_000, top: int = 6, device: str = "cpu",
                  progress: bool = True, predicted_frames: str | os.PathLike | None = None) -> dict:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    scorer = load_reward(checkpoint, device=device)
    cfg = scorer.config
    hp = cfg["train"]
    snap_path = snapshot or cfg["snapshot"]["path"]
    snap = open_snapshot(snap_path)
    if snap.content_hash != cfg["snapshot"]["content_hash"]:
        raise ValueError(f"{snap_path}: content hash {snap.content_hash[:12]} differs from the snapshot the "
                         f"checkpoint was trained on ({cfg['snapshot']['content_hash'][:12]})")
    data = RewardData(snap, filter_do_nothing=hp["filter_do_nothing"], split=recorded_split(cfg["split"], len(snap)))
    emb = scorer.encode(data.instructions)
    predicted = None
    if predicted_frames is not None:  # before any scoring: a bad checkpoint fails fast (PredictedFramesError)
        predicted, dyn_hash = predicted_finals(snap, predicted_frames, out, progress=progress)
    report: dict = {"checkpoint": str(checkpoint), "step": cfg["step"], "snapshot": str(data.snapshot.path),
                    "content_hash": data.snapshot.content_hash, "text_encoder": cfg["text_encoder"]["name"],
                    "hyperparameters": hp, "data": data.summary()}

    # 1. Held-out pairs: the test split (an older checkpoint without one: its validation split, said so).
    held = "test" if len(data.split_rows["test"]) else "val"
    report["held_out_split"] = held
    ev = eval_pairs(data, held, seed=hp["split_seed"] + (3 if held == "test" else 2))
    scores = _score_pairs(scorer, data.frames, ev, emb)
    report["held_out"] = _held_out_figures(scores, ev)
    auc = roc_auc(scores, ev.label)
    if predicted is not None:
        pred_scores = _score_pairs(scorer, data.frames, ev, emb, predicted=predicted)
        report["predicted_frames"] = {"dynamics": str(predicted_frames), "dynamics_hash": dyn_hash,
                                      "held_out": _held_out_figures(pred_scores, ev), "rankings": {}}
    with open(out / "heldout_scores.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["episode", "t_first", "t_second", "kind", "instruction", "label", "score"])
        for i in range(len(ev)):
            w.writerow([ev.episode[i], ev.t_first[i], ev.t_second[i], KIND_NAMES[int(ev.kind[i])],
                        data.instructions[ev.instruction[i]], int(ev.label[i]), f"{scores[i]:.4f}"])
    curves = {"held-out pairs": (*roc_curve(scores, ev.label), auc)}

    # 2. Rankings of every held-out transition for the six evaluation instructions.
    test_eps = data.split[held]
    last = data.num_frames - 1
    s0 = np.asarray(data.frames[test_eps, :, 0])
    sT = np.asarray(data.frames[test_eps, :, last])
    sT_pred = None if predicted is None else np.asarray(predicted[test_eps])
    states = np.asarray(data.snapshot.states[test_eps][:, [0, last]])
    label_of = {}
    for r in data.snapshot.labels:
        label_of.setdefault(r["episode_index"], r["instruction"] + (" [flagged]" if r["did_nothing"] or
                                                                     r["cant_tell"] else ""))
    captions = [label_of.get(int(e), "(no label)") for e in test_eps]
    task_emb = scorer.encode([t.instruction for t in TASKS.values()])
    ranking = {}
    rows = []
    for k, (name, task) in enumerate(TASKS.items()):
        sc = scorer.score(s0, sT, task_emb[k]).cpu().numpy()
        success = np.array([task.success(a, b) for a, b in states])
        order = np.argsort(-sc, kind="stable")
        n_top = min(top, len(sc))
        ranking[task.instruction] = {
            "auc_vs_success": _safe(roc_auc(sc, success)), "successes": int(success.sum()),
            "episodes": int(len(sc)), f"success_rate_top{n_top}": _safe(success[order[:n_top]].mean()),
            f"success_rate_bottom{n_top}": _safe(success[order[::-1][:n_top]].mean()),
            "grid": f"ranking_{name}.png"}
        ranking_grid(out / f"ranking_{name}.png", task.instruction, s0, sT, sc, captions, top)
        if sT_pred is not None:
            sp = scorer.score(s0, sT_pred, task_emb[k]).cpu().numpy()
            order_p = np.argsort(-sp, kind="stable")
            report["predicted_frames"]["rankings"][task.instruction] = {
                "auc_vs_success": _safe(roc_auc(sp, success)),
                f"success_rate_top{n_top}": _safe(success[order_p[:n_top]].mean())}
        for pos, e in enumerate(order):
            rows.append([task.instruction, pos + 1, int(test_eps[e]), f"{sc[e]:.4f}", int(success[e]), captions[e]])
    with open(out / "rankings.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["instruction", "rank", "episode", "score", "task_success", "episode_label"])
        w.writerows(rows)
    report["rankings"] = ranking

    # 3. Fresh random episodes from the simulator.
    if fresh_episodes > 0:
        # in the scene the training data came from (docs/scene.md, "Mug slides")
        scene = trained_scene(cfg)
        f0, fT, st0, stT, labels = _fresh_episodes(fresh_episodes, fresh_seed, data.snapshot.cameras,
                                                   data.image_size, data.num_frames - 1, progress,
                                                   mug_slides=scene if isinstance(scene, str) else None)
        drop = hp["filter_do_nothing"] in (True, "on")  # procedural labels: only "on" drops "do nothing"
        own = [i for i, l in enumerate(labels) if not (drop and l == "do nothing")]
        fresh = {"episodes": fresh_episodes, "seeds": [fresh_seed, fresh_seed + fresh_episodes - 1],
                 "labelled": len(own)}
        if own:
            e = scorer.encode([labels[i] for i in own])
            pos = scorer.score(f0[own], fT[own], e).cpu().numpy()
            flip = scorer.score(fT[own], f0[own], e).cpu().numpy()
            # Another fresh episode's (different) label on this episode's transition should score < 0.5.
            rng = np.random.default_rng(fresh_seed)
            other = []
            for i in own:
                cands = [labels[j] for j in own if labels[j] != labels[i]]
                other.append(cands[rng.integers(len(cands))] if cands else None)
            keep = [k for k, o in enumerate(other) if o is not None]
            fresh["own_label_positive_rate"] = _safe((pos > 0.5).mean())
            fresh["own_label_flipped_negative_rate"] = _safe((flip < 0.5).mean())
            if keep:
                sel = [own[k] for k in keep]
                diff = scorer.score(f0[sel], fT[sel], scorer.encode([other[k] for k in keep])).cpu().numpy()
                fresh["other_label_negative_rate"] = _safe((diff < 0.5).mean())
                fresh["label_agreement"] = _safe(np.mean(np.r_[pos > 0.5, flip < 0.5, diff < 0.5]))
            fresh["own_label_unseen_instruction_share"] = _safe(np.mean([labels[i] not in set(data.instructions)
                                                                         for i in own]))
        per_task, all_s, all_y = {}, [], []
        for k, (name, task) in enumerate(TASKS.items()):
            sc = scorer.score(f0, fT, task_emb[k]).cpu().numpy()
            y = np.array([task.success(a, b) for a, b in zip(st0, stT)])
            pred = sc > 0.5
            per_task[task.instruction] = {"agreement": _safe((pred == y).mean()), "successes": int(y.sum()),
                                          "predicted_positive": int(pred.sum()), "auc": _safe(roc_auc(sc, y)),
                                          "recall": _safe(pred[y].mean()) if y.any() else None,
                                          "precision": _safe(y[pred].mean()) if pred.any() else None}
            all_s.append(sc), all_y.append(y)
        all_s, all_y = np.concatenate(all_s), np.concatenate(all_y)
        fresh["tasks"] = per_task
        fresh["tasks_overall"] = {"agreement": _safe(((all_s > 0.5) == all_y).mean()),
                                  "auc": _safe(roc_auc(all_s, all_y)),
                                  "balanced_accuracy": _safe(0.5 * ((all_s[all_y] > 0.5).mean() +
                                                                    (all_s[~all_y] <= 0.5).mean()))
                                  if all_y.any() and (~all_y).any() else None}
        if all_y.any():
            curves["fresh episodes x 6 tasks"] = (*roc_curve(all_s, all_y), roc_auc(all_s, all_y))
        report["fresh"] = fresh
    _plot_roc(out / "roc.png", curves)
    atomic_write_text(out / "report.json", json.dumps(report, indent=2))
    return report
