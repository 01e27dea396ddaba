"""How well dynamics models predict from the evaluation's start states, against from the collection's.

Every training episode starts at the collection reset, whose hand starts at one of two places (docs/scene.md);
the evaluation starts each task's hand elsewhere, at rest. So the context frames the planner gives the model are
unlike any context frame it was trained on. This rolls uniform random action sequences (the planner's first CEM
iteration) from evaluation start states in the true simulator and from collection resets, renders all 20 frames,
and prints each model's PSNR against them, mean over the horizons and at the last one, per task.

Run from the repository root (it prints eval_start_psnr.txt; the models are compare_dyn_kinds.py's):

    MUJOCO_GL=egl python results/small/variants/unlimited/eval_start_psnr.py --starts 24 --sequences 4 \\
        --dynamics dyndata12k=DYN --dynamics dynwalk12k=DYN2 ...
"""

import argparse
import sys

import numpy as np
import torch

sys.path[:0] = ["."]
from lorel.dynamics import load_dynamics  # noqa: E402
from lorel.dynamics.metrics import psnr  # noqa: E402
from lorel.envs import TASKS, LorelTabletopEnv  # noqa: E402
from lorel.eval.runner import trial_rng  # noqa: E402
from lorel.plan.models import images_to_tensor  # noqa: E402


def episodes(env, layout_of, n_starts: int, sequences: int, seed: int):
    """[(context (V, H, W, 3), measured hand (3,), actions (S, 20, 5), frames (S, 20, V, H, W, 3))] per start."""
    g = np.random.default_rng(seed)
    out = []
    for k in range(n_starts):
        layout = layout_of(k)
        env.reset(options={"layout": layout})
        state, ctx, hand = env.get_state(), env.render_images(), env.hand
        acts = g.uniform(-1, 1, (sequences, 20, 5)).astype(np.float32)
        frames = np.empty((sequences, 20, *ctx.shape), np.uint8)
        for s in range(sequences):
            env.set_state(state)
            for t in range(20):
                obs, *_ = env.step(acts[s, t])
                frames[s, t] = obs["image"]
        out.append((ctx, hand, acts, frames))
    return out


def score(model, eps, hand_from: str) -> tuple[float, float]:
    """Mean PSNR over the horizons and at the last one, over every sequence of ``eps``."""
    means, lasts = [], []
    for ctx, hand, acts, frames in eps:
        x = images_to_tensor(ctx)
        measured = torch.tensor(hand, dtype=torch.float32)[None] if model.cfg.hand_walk and hand_from == "observation" \
            else None
        with torch.no_grad():
            pred = model.rollout(model.encode(x, measured), torch.from_numpy(acts))
        tgt = images_to_tensor(frames.reshape(-1, *frames.shape[2:])).reshape(pred.shape)
        p = psnr(pred, tgt).mean(-1)  # (S, 20), mean over views
        means.append(p.mean(1))
        lasts.append(p[:, -1])
    return float(torch.cat(means).mean()), float(torch.cat(lasts).mean())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dynamics", action="append", required=True, help="NAME=RUN (repeat)")
    ap.add_argument("--starts", type=int, default=8, help="start states a task (evaluation seed 0)")
    ap.add_argument("--sequences", type=int, default=4, help="random action sequences a start state")
    ap.add_argument("--mug-slides", default="unlimited")
    ap.add_argument("--seed", type=int, default=0, help="seed of the actions and of the collection resets")
    a = ap.parse_args()
    models = {}
    for item in a.dynamics:
        name, _, path = item.partition("=")
        if not path:
            ap.error(f"--dynamics {item!r}: give NAME=RUN")
        models[name] = load_dynamics(path).model
    torch.manual_seed(0)
    env = LorelTabletopEnv(mug_slides=a.mug_slides, max_episode_steps=10**9)
    from lorel.envs import random_layout

    sets = {name: episodes(env, lambda k, t=task, n=name: t.start(trial_rng(n, 0, k)), a.starts, a.sequences, a.seed)
            for name, task in TASKS.items()}
    g = np.random.default_rng(a.seed + 1)
    sets["collection reset"] = episodes(env, lambda k: random_layout(g), a.starts * 2, a.sequences, a.seed + 2)
    env.close()
    print(f"PSNR (dB) of each model's prediction of {a.sequences} uniform random action sequences from each of "
          f"{a.starts} evaluation start states a task (seed 0), and from {2 * a.starts} collection resets; "
          "mean over the 20 horizons / at the last one")
    columns = [(name, "observation") for name in models]
    columns += [(name, "image") for name, m in models.items() if m.cfg.hand_walk]
    head = [f"{n}{' (start from the image)' if h == 'image' else ''}" for n, h in columns]
    print(f"  {'start states':22s} " + " | ".join(f"{h:>24s}" for h in head))
    for name, eps in sets.items():
        cells = []
        for n, h in columns:
            mean, last = score(models[n], eps, h)
            cells.append(f"{mean:5.2f} / {last:5.2f}")
        print(f"  {name:22s} " + " | ".join(f"{c:>24s}" for c in cells))


if __name__ == "__main__":
    main()
