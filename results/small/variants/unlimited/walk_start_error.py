"""A hand-walk dynamics model's estimate of the hand's start, from the context frame, at the evaluation's start
states: against the hand's target (where the walk really starts) and the hand itself, per task.

The collection reset starts the hand at one of two places (docs/scene.md), so the estimate is trained on those
alone; the evaluation starts each task's hand elsewhere. Run from the repository root (it prints
walk_start_error.txt; DYN is the dynwalk12k run of compare_dyn_kinds.py):

    MUJOCO_GL=egl python results/small/variants/unlimited/walk_start_error.py --dynamics DYN --starts 24
"""

import argparse
import sys

import numpy as np
import torch

sys.path[:0] = ["."]
from lorel.dynamics import load_dynamics  # noqa: E402
from lorel.envs import TASKS, LorelTabletopEnv  # noqa: E402
from lorel.eval.methods import _observe  # noqa: E402
from lorel.eval.runner import trial_rng  # noqa: E402
from lorel.plan.models import images_to_tensor  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dynamics", required=True, help="a hand_walk dynamics run folder")
    ap.add_argument("--starts", type=int, default=24, help="evaluation start states a task (seed 0)")
    ap.add_argument("--mug-slides", default="unlimited")
    a = ap.parse_args()
    model = load_dynamics(a.dynamics).model
    if not model.cfg.hand_walk:
        ap.error(f"{a.dynamics}: not a hand_walk model")
    env = LorelTabletopEnv(mug_slides=a.mug_slides)
    print(f"the start estimate of {a.dynamics} at {a.starts} evaluation start states a task (seed 0, scene "
          f"{a.mug_slides}): RMS error in cm, x / y / z, against the hand's target and against the hand")
    try:
        for name, task in TASKS.items():
            est, target, hand = [], [], []
            for k in range(a.starts):
                env.reset(options={"layout": task.start(trial_rng(name, 0, k))})
                obs = _observe(env)
                with torch.no_grad():
                    est.append(model.from_box(model.encode(images_to_tensor(obs.images)).hand)[0].numpy())
                target.append(env.data.mocap_pos[0].copy())
                hand.append(obs.hand)
            est, target, hand = (np.array(x) for x in (est, target, hand))

            def rms(x):
                return " / ".join(f"{v:4.1f}" for v in np.sqrt(((x * 100) ** 2).mean(0)))

            print(f"  {name:22s} target at {np.round(target.mean(0), 3)}: estimate - target {rms(est - target)}; "
                  f"estimate - hand {rms(est - hand)}; hand - target {rms(hand - target)}")
    finally:
        env.close()


if __name__ == "__main__":
    main()
