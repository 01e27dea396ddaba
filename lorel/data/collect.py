"""Random-policy data collection to MCAP episode files, one renderer per worker."""

from __future__ import annotations

import collections
import csv
import multiprocessing as mp
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..core.atomic import atomic_path
from .episode import Episode, EpisodeFileError, EpisodeReader, write_episode
from .labels import DO_NOTHING, procedural_label

ENV_ID = "LorelTabletop-v0"


def episode_name(seed: int) -> str:
    return f"ep_{seed:08d}.mcap"


@dataclass(frozen=True)
class CollectConfig:
    out: str
    episodes: int = 200
    seed: int = 0
    workers: int = 2
    steps: int = 20
    image_size: int = 64
    cameras: tuple[str, ...] = ("lorel_front",)


_ENV = None
_CFG: CollectConfig | None = None


def _init_worker(cfg: CollectConfig):
    global _ENV, _CFG
    os.environ.setdefault("MUJOCO_GL", "egl")
    from ..envs.tabletop import LorelTabletopEnv

    _CFG = cfg
    _ENV = LorelTabletopEnv(image_size=cfg.image_size, cameras=cfg.cameras, max_episode_steps=cfg.steps)


def rollout_random(env, seed: int, steps: int) -> Episode:
    """One uniform-random-policy episode; the same seed gives the same episode."""
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    images, states, actions = [obs["image"]], [obs["state"]], []
    for _ in range(steps):
        a = rng.uniform(-1.0, 1.0, 5).astype(np.float32)
        obs, *_ = env.step(a)
        actions.append(a)
        images.append(obs["image"])
        states.append(obs["state"])
    images = np.stack(images, axis=1)  # (V, T, H, W, 3)
    states = np.stack(states)
    return Episode(
        frames={c: images[i] for i, c in enumerate(env.cameras)},
        actions=np.stack(actions),
        states=states,
        metadata={"source": "sim", "env_id": ENV_ID, "seed": seed, "policy": "uniform_random",
                  "state_names": _state_names(), "procedural_label": procedural_label(states[0], states[-1], seed)},
    )


def _state_names():
    from ..envs.tabletop import STATE_NAMES

    return STATE_NAMES


def _collect_one(seed: int) -> tuple[int, str]:
    ep = rollout_random(_ENV, seed, _CFG.steps)
    write_episode(Path(_CFG.out) / episode_name(seed), ep)
    return seed, ep.metadata["procedural_label"]


def existing_label(path: Path) -> str | None:
    """The label of a complete episode file, or None if it must be (re)collected."""
    try:
        with EpisodeReader(path) as r:
            return r.metadata.get("procedural_label")
    except EpisodeFileError:
        return None


def collect(cfg: CollectConfig, progress: bool = True) -> dict:
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    seeds = range(cfg.seed, cfg.seed + cfg.episodes)
    labels: dict[int, str] = {}
    todo = []
    for s in seeds:
        lab = existing_label(out / episode_name(s)) if (out / episode_name(s)).exists() else None
        if lab is None:
            todo.append(s)
        else:
            labels[s] = lab
    skipped = len(labels)
    bar = tqdm(total=len(seeds), initial=skipped, desc="collect", unit="ep", disable=not progress)
    if todo:
        if cfg.workers <= 1:
            _init_worker(cfg)
            for s in todo:
                labels.update([_collect_one(s)])
                bar.update()
        else:
            ctx = mp.get_context("spawn")
            with ctx.Pool(cfg.workers, initializer=_init_worker, initargs=(cfg,)) as pool:
                for s, lab in pool.imap_unordered(_collect_one, todo, chunksize=4):
                    labels[s] = lab
                    bar.update()
    bar.close()
    write_labels_csv(out / "labels.csv", labels)
    return summarize(labels, skipped=skipped)


def write_labels_csv(path: Path, labels: dict[int, str]) -> None:
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["episode_id", "file", "instruction"])
        for s in sorted(labels):
            w.writerow([f"ep_{s:08d}", episode_name(s), labels[s]])


def summarize(labels: dict[int, str], skipped: int = 0) -> dict:
    counts = collections.Counter(labels.values())
    return {
        "episodes": len(labels),
        "skipped_existing": skipped,
        "unique_instructions": len(counts),
        "do_nothing_fraction": counts.get(DO_NOTHING, 0) / max(1, len(labels)),
        "top": counts.most_common(10),
    }
