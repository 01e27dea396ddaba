"""Trial runner: N trials per task per seed, success checked after every step.

Every trial is one JSON line in ``trials.jsonl``; a rerun skips the trials the
file already holds, so an interrupted evaluation resumes where it stopped.
Trials are spread over worker processes, each with its own simulator and its
own copy of the method's models (loaded once per worker).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..envs import TASKS
from .methods import build_method
from .specs import MethodSpec, TrialSpec, method_fingerprint

# Evaluation start states come from their own seed stream, disjoint from the
# collection seeds (which seed np.random.default_rng(episode_seed) directly).
EVAL_STREAM = 0x10BE1


def trial_rng(task: str, seed: int, trial: int) -> np.random.Generator:
    task_index = list(TASKS).index(task)
    return np.random.default_rng([EVAL_STREAM, seed, task_index, trial])


_WORKER: dict = {}


def _worker_init(cameras):
    import torch

    torch.set_num_threads(1)
    _WORKER["cameras"] = tuple(cameras)
    _WORKER["envs"] = {}
    _WORKER["methods"] = {}


def _env(scene: str):
    """This worker's simulator of one scene variant (made on first use)."""
    env = _WORKER["envs"].get(scene)
    if env is None:
        from ..envs import LorelTabletopEnv

        env = _WORKER["envs"][scene] = LorelTabletopEnv(cameras=_WORKER["cameras"], mug_slides=scene)
    return env


def _method(spec: MethodSpec, scene: str):
    m = _WORKER["methods"].get((spec, scene))
    if m is None:
        m = _WORKER["methods"][(spec, scene)] = build_method(spec, scene)
    return m


def run_trial(spec: TrialSpec, env=None, method=None) -> dict:
    env = env if env is not None else _env(spec.scene)
    if env.mug_slides != spec.scene:
        raise ValueError(f"trial {spec.base_key} is for the {spec.scene!r} scene, the simulator given is "
                         f"{env.mug_slides!r}")
    method = method if method is not None else _method(spec.method, spec.scene)
    task = TASKS[spec.task]
    rng = trial_rng(spec.task, spec.seed, spec.trial)
    layout = task.start(rng)
    obs, _ = env.reset(options={"layout": layout})
    s0 = env.qpos_state
    t0 = time.perf_counter()
    method.start(env, task, spec.instruction, layout, np.random.default_rng([EVAL_STREAM + 1, spec.seed, spec.trial]))
    success_step = None
    best_progress = 0.0
    for t in range(20):
        action = method.act(env, obs, t)
        obs, *_ = env.step(action)
        s = env.qpos_state
        best_progress = max(best_progress, task.progress(s0, s))
        if task.success(s0, s):
            success_step = t + 1
            break
    return {
        "key": spec.key, "fingerprint": spec.fingerprint, "experiment": spec.experiment,
        "method": spec.method.name, "task": spec.task,
        "seed": spec.seed, "trial": spec.trial, "instruction": spec.instruction, "category": spec.category,
        "scene": spec.scene, "success": success_step is not None, "success_step": success_step,
        "best_progress": float(best_progress), "wall_s": time.perf_counter() - t0,
        **method.trial_info(),
    }


def _run_in_worker(spec: TrialSpec) -> dict:
    return run_trial(spec)


def load_done(path: Path) -> dict[str, dict]:
    done = {}
    if path.exists():
        with open(path) as f:
            for line in f:
                line = line.strip()
                if not line:
                    continue
                try:
                    row = json.loads(line)
                except ValueError:
                    continue  # a line cut short by a kill; that trial runs again
                done[row["key"]] = row
    return done


class StaleTrialsError(ValueError):
    """trials.jsonl holds trials of the same names made with other models or settings."""


def with_fingerprints(specs: list[TrialSpec]) -> list[TrialSpec]:
    """Each trial with its method's fingerprint (hashing each method's model files once)."""
    cache: dict = {}
    out = []
    for s in specs:
        if not s.fingerprint:
            fp = cache.get(s.method)
            if fp is None:
                fp = cache[s.method] = method_fingerprint(s.method)
            s = replace(s, fingerprint=fp)
        out.append(s)
    return out


def check_stale(specs: list[TrialSpec], done: dict[str, dict], path: Path) -> None:
    """Refuse to resume over rows whose trial is wanted again but whose fingerprint differs: they were
    made with a retrained model (or other settings) and must not be counted as this run's."""
    by_base: dict[str, list[dict]] = {}
    for row in done.values():
        base = row["key"].rsplit("|", 1)[0] if row.get("fingerprint") else row["key"]
        by_base.setdefault(base, []).append(row)
    stale: dict[str, tuple[str, set]] = {}  # method -> (this run's fingerprint, the file's)
    n = 0
    for s in specs:
        for row in by_base.get(s.base_key, ()):
            if row.get("fingerprint") != s.fingerprint:
                n += 1
                stale.setdefault(s.method.name, (s.fingerprint, set()))[1].add(row.get("fingerprint") or "none")
    if n:
        what = "; ".join(f"{m}: this run {fp}, the file {', '.join(sorted(old))}"
                         for m, (fp, old) in sorted(stale.items()))
        raise StaleTrialsError(
            f"{path}: {n} trial row(s) were made with other models or settings than this run's ({what}); "
            "a retrained checkpoint or changed planner options makes old rows stale. Use a new --out folder, "
            "or move the file away to start over")


def run_trials(specs: list[TrialSpec], out_jsonl: str | os.PathLike, workers: int = 2,
               cameras=("lorel_front",), progress: bool = True) -> list[dict]:
    out_jsonl = Path(out_jsonl)
    out_jsonl.parent.mkdir(parents=True, exist_ok=True)
    specs = with_fingerprints(specs)
    done = load_done(out_jsonl)
    check_stale(specs, done, out_jsonl)
    todo = [s for s in specs if s.key not in done]
    # Group by method so each worker keeps few models in memory at once.
    todo.sort(key=lambda s: (s.method.name, s.task, s.seed, s.trial))
    bar = tqdm(total=len(specs), initial=len(specs) - len(todo), desc="trials", unit="trial", disable=not progress)
    if out_jsonl.exists() and out_jsonl.stat().st_size:
        with open(out_jsonl, "rb") as f:
            f.seek(-1, os.SEEK_END)
            torn = f.read(1) != b"\n"
        if torn:  # a killed run left half a line: end it so the next record starts clean
            with open(out_jsonl, "a") as f:
                f.write("\n")
    with open(out_jsonl, "a") as f:
        def record(row):
            f.write(json.dumps(row) + "\n")
            f.flush()
            done[row["key"]] = row
            bar.update()
            bar.set_postfix_str(f"{row['method']}/{row['task']}")

        if todo and workers <= 1:
            _worker_init(cameras)
            for s in todo:
                record(run_trial(s))
        elif todo:
            with mp.get_context("spawn").Pool(workers, initializer=_worker_init, initargs=(tuple(cameras),)) as pool:
                for row in pool.imap_unordered(_run_in_worker, todo, chunksize=1):
                    record(row)
    bar.close()
    return [done[s.key] for s in specs]
