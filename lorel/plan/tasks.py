"""Plan on the six simulated tasks and count successes: the planner's first figures
(the full protocol with baselines and seeds lives in lorel.eval)."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..core.atomic import atomic_write_text
from ..envs import TASKS, LorelTabletopEnv
from .cem import CEMConfig
from .factory import LoadedReward, build_cost
from .planner import Planner, run_task_episode

# `lorel plan tasks --cost` names -> factory cost kinds
COSTS = {"reward": "lorel", "oracle": "oracle"}


def evaluate_tasks(model, cfg: CEMConfig, cost_kind: str = "reward", reward: LoadedReward | None = None,
                   tasks: list[str] | None = None, trials: int = 5, seed: int = 0, image_size: int = 64,
                   cameras=("lorel_front",), progress: bool = True, keep_frames: int = 1) -> dict:
    """Success per task over ``trials`` start states (seeds seed..seed+trials-1 per task)."""
    names = list(tasks or TASKS)
    unknown = [n for n in names if n not in TASKS]
    if cost_kind not in COSTS:
        raise ValueError(f"unknown cost {cost_kind!r}; choose reward or oracle")
    if cost_kind == "reward" and reward is None:
        raise ValueError("the reward cost needs a reward checkpoint (--reward)")
    if unknown:
        raise ValueError(f"unknown task(s) {unknown}; choose from {sorted(TASKS)}")
    env = LorelTabletopEnv(image_size=image_size, cameras=tuple(cameras), max_episode_steps=cfg.episode_steps)
    out = {"config": cfg.to_dict(), "cost": cost_kind, "model": f"{model.name}:{model.version}",
           "reward": reward.version if cost_kind == "reward" else None, "trials": trials, "seed": seed,
           "tasks": {}, "frames": {}}
    bar = tqdm(total=len(names) * trials, desc="tasks", unit="ep", disable=not progress)
    t0 = time.time()
    try:
        for name in names:
            task = TASKS[name]
            cost = build_cost(COSTS[cost_kind], task=task, instruction=task.instruction, reward=reward)
            planner = Planner(model, cost, cfg)
            eps = []
            for k in range(trials):
                r = run_task_episode(env, task, planner, seed=seed + k)
                eps.append(r.to_dict())
                if k < keep_frames:
                    out["frames"].setdefault(name, []).append(r.frames)
                bar.update(1)
                bar.set_postfix(task=name, ok=sum(e["success"] for e in eps))
            succ = [e["success"] for e in eps]
            out["tasks"][name] = {"instruction": task.instruction, "successes": int(sum(succ)), "trials": trials,
                                  "success_rate": float(np.mean(succ)), "episodes": eps}
    finally:
        bar.close()
        env.close()
    out["average_success"] = float(np.mean([t["success_rate"] for t in out["tasks"].values()]))
    out["elapsed_s"] = round(time.time() - t0, 1)
    return out


def save_task_figures(result: dict, out: str | os.PathLike) -> None:
    """result.json (without frames), table.md, a bar chart and executed-episode strips."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    frames = result.get("frames", {})
    slim = {k: v for k, v in result.items() if k != "frames"}
    atomic_write_text(out / "result.json", json.dumps(slim, indent=2))
    lines = [f"model {result['model']}, cost {result['cost']}"
             + (f" ({result['reward']})" if result.get("reward") else "")
             + f", CEM M={result['config']['samples']} H={result['config']['horizon']} "
               f"iters={result['config']['iterations']}", "",
             "| task | successes | rate |", "|---|---|---|"]
    for name, t in result["tasks"].items():
        lines.append(f"| {name} | {t['successes']}/{t['trials']} | {t['success_rate']:.0%} |")
    lines.append(f"| average | | {result['average_success']:.0%} |")
    (out / "table.md").write_text("\n".join(lines) + "\n")

    names = list(result["tasks"])
    fig, ax = plt.subplots(figsize=(7, 3))
    ax.bar(range(len(names)), [result["tasks"][n]["success_rate"] * 100 for n in names])
    ax.set_xticks(range(len(names)), [n.replace("_", "\n") for n in names], fontsize=7)
    ax.set_ylabel("success %")
    ax.set_ylim(0, 100)
    ax.set_title(f"{result['model']} + {result['cost']}, {result['trials']} trials/task", fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "success.png", dpi=90)
    plt.close(fig)

    if frames:
        rows = [(n, f) for n, fs in frames.items() for f in fs[:1]]
        cols = 6
        fig, axes = plt.subplots(len(rows), cols, figsize=(1.2 * cols, 1.3 * len(rows)))
        axes = np.atleast_2d(axes)
        for i, (name, f) in enumerate(rows):
            pick = np.linspace(0, len(f) - 1, cols).round().astype(int)
            for j, t in enumerate(pick):
                axes[i, j].imshow(f[t, 0])
                axes[i, j].set_xticks([]), axes[i, j].set_yticks([])
                if j == 0:
                    ok = result["tasks"][name]["episodes"][0]["success"]
                    axes[i, j].set_ylabel(f"{name}\n{'ok' if ok else 'fail'}", fontsize=6)
                if i == 0:
                    axes[i, j].set_title(f"t={t}", fontsize=7)
        fig.tight_layout(pad=0.2)
        fig.savefig(out / "episodes.png", dpi=80)
        plt.close(fig)
        from PIL import Image

        Image.open(out / "episodes.png").convert("RGB").quantize(256).save(out / "episodes.png", optimize=True)
