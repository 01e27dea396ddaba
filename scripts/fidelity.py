"""Scene fidelity check: the uniform random policy from each task's start states.

Prints the success rate per task next to the paper's Random row (FACTS.md).
Large gaps mean the scene, action scaling or start states differ from the
paper's. Rendering is off: success depends on the state alone.

    python scripts/fidelity.py --trials 300
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
from tqdm import tqdm

from lorel.envs import TASKS, LorelTabletopEnv

PAPER_RANDOM = {"close_drawer": 52, "open_drawer": 14, "turn_faucet_left": 24, "turn_faucet_right": 15,
                "move_black_mug_right": 12, "move_white_mug_down": 5}


def random_trials(task_name: str, trials: int, seed: int, env: LorelTabletopEnv) -> float:
    task = TASKS[task_name]
    rng = np.random.default_rng(seed)
    wins = 0
    for _ in range(trials):
        env.reset(options={"layout": task.start(rng)})
        s0 = env.qpos_state
        for _ in range(20):
            env.step(rng.uniform(-1, 1, 5))
            if task.success(s0, env.qpos_state):
                wins += 1
                break
    return wins / trials


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", help="also write the rates here")
    args = ap.parse_args(argv)
    env = LorelTabletopEnv(render=False)
    t0 = time.time()
    rates = {}
    for i, name in enumerate(tqdm(TASKS, desc="tasks")):
        rates[name] = random_trials(name, args.trials, args.seed + i, env)
    print(f"\nuniform random policy, {args.trials} trials per task ({time.time() - t0:.0f} s)")
    print(f"{'task':24s} {'ours %':>7s} {'paper %':>8s}")
    for name, r in rates.items():
        print(f"{name:24s} {100 * r:7.1f} {PAPER_RANDOM[name]:8d}")
    mean = 100 * np.mean(list(rates.values()))
    print(f"{'average':24s} {mean:7.1f} {np.mean(list(PAPER_RANDOM.values())):8.1f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"trials": args.trials, "rates": rates, "paper_random_percent": PAPER_RANDOM}, f, indent=2)


if __name__ == "__main__":
    main()
