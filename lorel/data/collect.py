"""Random-policy data collection to MCAP episode files, one renderer per worker."""

from __future__ import annotations

import collections
import csv
import multiprocessing as mp
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..core.atomic import atomic_path
from ..cli import CLIError
from .episode import Episode, EpisodeFileError, EpisodeReader, write_episode
from .labels import DO_NOTHING, procedural_label

ENV_ID = "LorelTabletop-v0"
# How an episode's seed drives it (recorded in each episode; docs/scene.md, "Data protocol").
SEED_PROTOCOL = "SeedSequence(seed).spawn(2): reset, actions"


class CollectError(CLIError, RuntimeError):
    """A collection that cannot go on (a worker that could not start, a folder of other episodes).

    A CLIError, so `lorel collect` and `lorel serve --demo` (which collects) both
    end with this one line instead of a traceback."""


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
    mug_slides: str | None = None  # None: the scene's default (lorel.envs.DEFAULT_MUG_SLIDES)
    # share of episodes started at an evaluation task's start state instead of the collection reset (a change of
    # the paper's protocol, recorded in each episode; docs/scene.md, "Data protocol"); 0 keeps the protocol
    eval_starts: float = 0.0

    def __post_init__(self):
        if not isinstance(self.eval_starts, (int, float)) or not 0.0 <= self.eval_starts <= 1.0:
            raise CollectError(f"--eval-starts must be a share between 0 and 1, got {self.eval_starts}")


_ENV = None
_CFG: CollectConfig | None = None
_INIT_ERROR: str | None = None


def _init_worker(cfg: CollectConfig):
    """Pool initializer. It must not raise: a Pool respawns a worker whose initializer
    fails, forever, so the failure is kept and reported by the first task instead."""
    global _ENV, _CFG, _INIT_ERROR
    _CFG, _ENV, _INIT_ERROR = cfg, None, None
    try:
        _ENV = _make_env(cfg)
    except Exception as exc:
        _INIT_ERROR = f"{type(exc).__name__}: {exc}"


def _make_env(cfg: CollectConfig):
    from ..envs.scene import DEFAULT_MUG_SLIDES
    from ..envs.tabletop import LorelTabletopEnv

    return LorelTabletopEnv(image_size=cfg.image_size, cameras=cfg.cameras, max_episode_steps=cfg.steps,
                            mug_slides=cfg.mug_slides or DEFAULT_MUG_SLIDES)


def episode_streams(seed: int) -> tuple[np.random.Generator, np.random.Generator]:
    """Independent (reset, action) generators of one episode: the two children of
    ``SeedSequence(seed)``, so the actions say nothing about the start state."""
    reset_ss, action_ss = np.random.SeedSequence(seed).spawn(2)
    return np.random.default_rng(reset_ss), np.random.default_rng(action_ss)


def episode_start(seed: int, eval_starts: float) -> str | None:
    """Which start an episode of a collection with ``eval_starts`` > 0 gets: "collection" or an evaluation task's
    name, drawn from the third child of ``SeedSequence(seed)`` (the first two are :func:`episode_streams`'s, so
    an episode that keeps the collection reset is the one the protocol's collection has under its seed)."""
    if not 0.0 <= eval_starts <= 1.0:  # NaN too
        raise ValueError(f"eval_starts must be a share between 0 and 1, got {eval_starts}")
    if eval_starts == 0:
        return None
    from ..envs.tasks import TASKS

    g = np.random.default_rng(np.random.SeedSequence(seed).spawn(3)[2])
    draw, pick = g.random(), int(g.integers(len(TASKS)))
    return list(TASKS)[pick] if draw < eval_starts else "collection"


def rollout_random(env, seed: int, steps: int, eval_starts: float = 0.0) -> Episode:
    """One uniform-random-policy episode; the same seed gives the same episode. With ``eval_starts`` > 0 that
    share of episodes starts from an evaluation task's start chain (its reset, start values and hand start)."""
    from ..envs.tabletop import random_layout
    from ..envs.tasks import TASKS

    reset_rng, action_rng = episode_streams(seed)
    start = episode_start(seed, eval_starts)
    layout = TASKS[start].start(reset_rng) if start not in (None, "collection") else random_layout(reset_rng)
    obs, _ = env.reset(options={"layout": layout})
    images, states, actions = [obs["image"]], [obs["state"]], []
    for _ in range(steps):
        a = action_rng.uniform(-1.0, 1.0, 5).astype(np.float32)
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
                  "seed_protocol": SEED_PROTOCOL, "mug_slides": env.mug_slides,
                  "state_names": _state_names(), "procedural_label": procedural_label(states[0], states[-1], seed),
                  **({} if start is None else {"eval_starts": float(eval_starts), "start": start})},
    )


def _state_names():
    from ..envs.tabletop import STATE_NAMES

    return STATE_NAMES


def _worker_failed(detail: str) -> CollectError:
    return CollectError(f"a collection worker could not start the simulator: {detail}")


def _collect_one(seed: int) -> tuple[int, str]:
    if _INIT_ERROR is not None:
        raise _worker_failed(_INIT_ERROR)
    ep = rollout_random(_ENV, seed, _CFG.steps, _CFG.eval_starts)
    write_episode(Path(_CFG.out) / episode_name(seed), ep)
    return seed, ep.metadata["procedural_label"]


def existing_label(path: Path, mug_slides: str | None = None, eval_starts: float = 0.0) -> str | None:
    """The label of a complete episode file, or None if it must be (re)collected.

    A complete file made under another seed protocol or scene variant is refused:
    resuming into it would mix two datasets."""
    from ..envs.scene import DEFAULT_MUG_SLIDES

    try:
        with EpisodeReader(path) as r:
            meta = r.metadata
    except EpisodeFileError:
        return None
    want = {"seed_protocol": SEED_PROTOCOL, "mug_slides": mug_slides or DEFAULT_MUG_SLIDES,
            "eval_starts": float(eval_starts) if eval_starts > 0 else None}
    for key, value in want.items():
        if meta.get(key) != value:
            def say(v):  # the share as the option reads it: a file without one was collected at 0
                return f"{v!r}" if key != "eval_starts" else f"{v or 0:g}"

            raise CollectError(f"{path}: collected with {key}={say(meta.get(key))}, this collection uses "
                               f"{say(value)}; collect into a new --out folder")
    return meta.get("procedural_label")


def collect(cfg: CollectConfig, progress: bool = True) -> dict:
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    seeds = range(cfg.seed, cfg.seed + cfg.episodes)
    labels: dict[int, str] = {}
    todo = []
    for s in seeds:
        path = out / episode_name(s)
        lab = existing_label(path, cfg.mug_slides, cfg.eval_starts) if path.exists() else None
        if lab is None:
            todo.append(s)
        else:
            labels[s] = lab
    skipped = len(labels)
    bar = tqdm(total=len(seeds), initial=skipped, desc="collect", unit="ep", disable=not progress)
    try:
        if todo and cfg.workers <= 1:
            _init_worker(cfg)
            for s in todo:
                labels.update([_collect_one(s)])
                bar.update()
        elif todo:
            ctx = mp.get_context("spawn")
            # Leaving the with-block terminates the pool, also when a task raised.
            with ctx.Pool(cfg.workers, initializer=_init_worker, initargs=(cfg,)) as pool:
                for s, lab in pool.imap_unordered(_collect_one, todo, chunksize=4):
                    labels[s] = lab
                    bar.update()
    finally:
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
