"""The paper's random-policy protocol on the evaluation tasks (docs/scene.md, "Fidelity").

Uniform actions in [-1, 1] for 20 steps from each task's start state, success
checked after every step. Trial ``i`` of task ``k`` draws its start state and
its actions from two independent streams spawned from
``SeedSequence([seed, k, i])``, so a trial's result does not depend on the
worker count or on the other trials. Success depends on the state alone, so
nothing is rendered.
"""

from __future__ import annotations

import math
import multiprocessing as mp
from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from .tabletop import HORIZON
from .tasks import TASKS

# Random row of the paper's figure (close drawer .. white mug down), percent.
PAPER_RANDOM = {"close_drawer": 52, "open_drawer": 14, "turn_faucet_left": 24, "turn_faucet_right": 15,
                "move_black_mug_right": 12, "move_white_mug_down": 5}
PAPER_TRIALS = 300  # 3 seeds x 100 trials a task

# Ours on the default scene (limited mug slides), percent, measured with
# `python scripts/fidelity.py --trials 1000 --workers 2 --seed 0` (docs/scene.md,
# "Fidelity"); the slow test checks that the scene still gives these.
MEASURED_1000 = {"close_drawer": 54.8, "open_drawer": 19.3, "turn_faucet_left": 8.1, "turn_faucet_right": 9.8,
                 "move_black_mug_right": 4.8, "move_white_mug_down": 11.5}


def trial_streams(seed: int, task_index: int, trial: int) -> tuple[np.random.Generator, np.random.Generator]:
    """(start-state stream, action stream) of one trial."""
    reset_ss, action_ss = np.random.SeedSequence([seed, task_index, trial]).spawn(2)
    return np.random.default_rng(reset_ss), np.random.default_rng(action_ss)


def random_trial(env, task_name: str, seed: int, trial: int) -> bool:
    task = TASKS[task_name]
    reset_rng, action_rng = trial_streams(seed, list(TASKS).index(task_name), trial)
    env.reset(options={"layout": task.start(reset_rng)})
    s0 = env.qpos_state
    for _ in range(HORIZON):
        env.step(action_rng.uniform(-1.0, 1.0, 5))
        if task.success(s0, env.qpos_state):
            return True
    return False


_ENV = None


def _init(mug_slides: str):
    global _ENV
    from .tabletop import LorelTabletopEnv

    _ENV = LorelTabletopEnv(render=False, mug_slides=mug_slides)


def _run(job: tuple[str, int, int]) -> tuple[str, bool]:
    name, seed, trial = job
    return name, random_trial(_ENV, name, seed, trial)


@dataclass(frozen=True)
class Rate:
    successes: int
    trials: int

    @property
    def rate(self) -> float:
        return self.successes / self.trials

    def diff_ci(self, paper_percent: float, paper_trials: int = PAPER_TRIALS) -> tuple[float, float, float]:
        """Ours minus the paper's, in points, with a normal 95 % interval that counts the
        sampling error of both (the paper's rate as ``paper_trials`` Bernoulli trials)."""
        p, q = self.rate, paper_percent / 100
        se = math.sqrt(p * (1 - p) / self.trials + q * (1 - q) / paper_trials)
        d = p - q
        return 100 * d, 100 * (d - 1.96 * se), 100 * (d + 1.96 * se)


def random_policy_rates(trials: int, seed: int = 0, workers: int = 2, mug_slides: str | None = None,
                        tasks: list[str] | None = None, progress: bool = True) -> dict[str, Rate]:
    from .scene import DEFAULT_MUG_SLIDES

    mug_slides = mug_slides or DEFAULT_MUG_SLIDES
    names = list(tasks or TASKS)
    unknown = [n for n in names if n not in TASKS]
    if unknown:
        raise ValueError(f"unknown task(s) {unknown}; choose from {sorted(TASKS)}")
    jobs = [(n, seed, i) for n in names for i in range(trials)]
    wins = {n: 0 for n in names}
    bar = tqdm(total=len(jobs), desc="random policy", unit="trial", disable=not progress)
    try:
        if workers <= 1:
            _init(mug_slides)
            results = map(_run, jobs)
            for name, ok in results:
                wins[name] += ok
                bar.update()
        else:
            with mp.get_context("spawn").Pool(workers, initializer=_init, initargs=(mug_slides,)) as pool:
                for name, ok in pool.imap_unordered(_run, jobs, chunksize=8):
                    wins[name] += ok
                    bar.update()
    finally:
        bar.close()
    return {n: Rate(wins[n], trials) for n in names}


def faucet_drag_study(env, trials: int, seed: int = 0) -> dict:
    """Faucet tasks: success from s0 (the protocol) and from the value the task set, before the
    evaluation chain's hand move dragged the faucet; the drag itself; success by hand-start branch.
    The trials are those of ``random_trial`` (same streams)."""
    from .tabletop import QPOS_FAUCET

    out = {}
    for name in ("turn_faucet_left", "turn_faucet_right"):
        task = TASKS[name]
        wins_s0 = wins_set = 0
        drags, branch, ok = [], [], []
        for i in range(trials):
            reset_rng, action_rng = trial_streams(seed, list(TASKS).index(name), i)
            layout = task.start(reset_rng)
            env.reset(options={"layout": layout})
            s0 = env.qpos_state.astype(np.float64)
            ref = s0.copy()
            ref[QPOS_FAUCET] = layout.task.faucet
            a = b = False
            for _ in range(HORIZON):
                env.step(action_rng.uniform(-1.0, 1.0, 5))
                s = env.qpos_state
                a, b = a or task.success(s0, s), b or task.success(ref, s)
                if a and b:
                    break
            wins_s0 += a
            wins_set += b
            drags.append(s0[QPOS_FAUCET] - layout.task.faucet)
            branch.append(bool(np.allclose(layout.hand, [0.0, 0.5, 0.07])))
            ok.append(a)
        d, br, ok = np.array(drags), np.array(branch), np.array(ok)
        out[name] = {"success_from_s0": wins_s0 / trials, "success_from_set_value": wins_set / trials,
                     "drag_mean_rad": float(d.mean()), "dragged_left_over_0.05": float(np.mean(d > 0.05)),
                     "dragged_right_over_0.05": float(np.mean(d < -0.05)),
                     "success_hand_began_at_default": float(ok[br].mean()) if br.any() else None,
                     "success_hand_began_elsewhere": float(ok[~br].mean()) if (~br).any() else None}
    return out
