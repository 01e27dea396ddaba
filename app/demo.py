"""`lorel serve --demo`: a small simulated dataset, demo users and the shipped demo models, so a fresh clone has
something to label and something that plans."""

from __future__ import annotations

import json
from pathlib import Path

from sqlalchemy import func, select

from lorel.core.atomic import atomic_write_text

from .db import Store
from .ingest import ingest_folder
from .models import Annotator, Dataset
from .links import sign_in_url
from .users import add_user, get_user, issue_token, user_for_token

DEMO_DATASET = "demo"
DEMO_SEED = 0


def ensure_demo(store: Store, *, episodes: int = 24, procedural_labels: bool = False, workers: int = 2) -> None:
    """Collect and ingest the demo episodes unless the store already has a dataset (resumable: both steps are)."""
    with store.reading() as s:
        datasets = s.scalar(select(func.count(Dataset.id)))
        demo = s.scalar(select(Dataset).where(Dataset.name == DEMO_DATASET))
    if datasets and demo is None:
        return  # a real store: leave it alone
    from lorel.data.collect import CollectConfig, collect

    out = store.settings.data_dir / "episodes" / DEMO_DATASET
    if demo is None or not any(out.glob("*.mcap")):
        print(f"demo: simulating {episodes} random-policy episodes into {out} (a minute or so) ...", flush=True)
    collect(CollectConfig(out=str(out), episodes=episodes, seed=DEMO_SEED, workers=workers), progress=True)
    rep = ingest_folder(store, out, dataset=DEMO_DATASET, procedural_labels=procedural_labels,
                        description="simulated tabletop episodes (uniform random policy) made by `lorel serve --demo`")
    print(f"demo: dataset '{DEMO_DATASET}': {rep.added} episodes added, {rep.already_present} already there"
          + (f", {rep.procedural_labels_added} procedural labels" if procedural_labels else ""), flush=True)
    for p in rep.problems:
        print(f"demo: skipped {p}", flush=True)


DEMO_TOKENS_FILE = "demo-tokens.json"  # in the data dir, readable by its owner only


def _load_demo_tokens(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def _save_demo_tokens(path: Path, tokens: dict) -> None:
    atomic_write_text(path, json.dumps(tokens), durable=True, mode=0o600)


def _user_link(store: Store, name: str, role: str, note: str, saved: dict | None = None) -> str:
    """A sign-in link for the user; with `saved` (the demo's token file), its still valid token is reused."""
    with store.writing() as s:
        a = get_user(s, name)
        old = saved.get(name) if saved is not None else None
        found = user_for_token(s, old) if isinstance(old, str) else None
        if a is not None and found is not None and found[0].id == a.id:
            token = old
        elif a is None:
            a, token = add_user(s, name, role, lifetime=store.settings.user_token_lifetime)
        else:
            token = issue_token(s, a, note=note, lifetime=store.settings.user_token_lifetime)
        role = a.role
    if saved is not None:
        saved[name] = token
    return sign_in_url(store.settings, role, token)


def sign_in_links(store: Store, *, demo: bool) -> list[tuple[str, str]]:
    """Links to print at start-up. The demo's tokens are kept in the data dir and reused while valid, so a
    restart does not mint a new admin token each time; other stores print a new admin link only when they
    have no admin (tokens are stored hashed, so an old link cannot be shown again)."""
    if demo:
        path = store.settings.data_dir / DEMO_TOKENS_FILE
        saved = _load_demo_tokens(path)
        before = dict(saved)
        links = [("annotator sign-in:", _user_link(store, "demo", "annotator", "serve --demo", saved)),
                 ("admin sign-in:", _user_link(store, "admin", "admin", "serve --demo", saved))]
        # The try page plans (a planner's or an admin's right): the demo's own admin token opens it, so a
        # restart still mints nothing new.
        links.append(("try a command:", f"{store.settings.base_url()}/try#token={saved['admin']}"))
        if saved != before:
            _save_demo_tokens(path, saved)
        return links
    with store.reading() as s:
        has_admin = s.scalar(select(Annotator.id).where(Annotator.role == "admin").limit(1)) is not None
    if not has_admin:
        return [("admin sign-in (new):", _user_link(store, "admin", "admin", "first start"))]
    base = store.settings.base_url()
    return [("annotator page:", f"{base}/annotate"), ("admin page:", f"{base}/admin"),
            ("sign-in links:", "lorel users add NAME [--admin]  /  lorel users link NAME")]


def use_demo_models(settings, folder: str | Path | None = None):
    """`serve --demo` plans with the shipped demo checkpoints (models/demo/, lorel/demo/models.py) unless a
    reward or dynamics checkpoint is configured. The models load into fp32 from their 16-bit files. Returns the
    settings to serve with; the LOREL_* variables are set too, for `--workers N` processes, which read them."""
    import os

    from lorel.demo import DemoModelsError, demo_model_paths

    if settings.reward_checkpoint or settings.dynamics_checkpoint:
        return settings
    try:
        reward, dynamics = demo_model_paths(folder)
    except DemoModelsError as exc:
        print(f"demo: POST /api/plan will answer 503: {exc}", flush=True)
        return settings
    os.environ["LOREL_REWARD_CHECKPOINT"], os.environ["LOREL_DYNAMICS_CHECKPOINT"] = str(reward), str(dynamics)
    print(f"demo: planning with the demo models in {reward.parent}", flush=True)
    return settings.model_copy(update={"reward_checkpoint": reward, "dynamics_checkpoint": dynamics})


# --- the try page's simulator (a demo feature: the plan's actions executed in lorel.envs) --------------------

class DemoSimulator:
    """Demo scenes by (seed, task) and the execution of a plan from them, for the try page (/try).

    One worker thread owns the MuJoCo scenes: their EGL contexts belong to the thread that made them, and one
    at a time keeps the demo from taking the CPU from annotators. A scene is the tabletop's reset with ``seed``
    (a random layout), or a task's start drawn from ``seed`` (lorel.envs.TASKS), so it can be made again."""

    def __init__(self):
        import concurrent.futures

        self._pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="lorel-demo-sim")
        self._envs: dict = {}  # (image_size, cameras) -> env, used in the pool's thread only

    def _env(self, size: int, cameras: tuple[str, ...]):
        from lorel.envs import LorelTabletopEnv

        env = self._envs.get((size, cameras))
        if env is None:
            env = self._envs[(size, cameras)] = LorelTabletopEnv(image_size=size, cameras=cameras,
                                                                 max_episode_steps=10**9)
        return env

    def _reset(self, seed: int, task: str | None, size: int, cameras: tuple[str, ...]):
        import numpy as np

        from lorel.envs import TASKS

        env = self._env(size, cameras)
        options = {"layout": TASKS[task].start(np.random.default_rng(seed))} if task else None
        obs, info = env.reset(seed=seed, options=options)
        return env, obs["image"], info["state"]

    def _scene(self, seed, task, size, cameras):
        return self._reset(seed, task, size, cameras)[1:]

    def _execute(self, seed, task, size, cameras, actions):
        import numpy as np

        env, image, s0 = self._reset(seed, task, size, cameras)
        frames = [image]
        for a in actions:
            obs, *_ = env.step(np.asarray(a, np.float32))
            frames.append(obs["image"])
        return np.stack(frames), s0, env.qpos_state

    def scene(self, seed: int, task: str | None, size: int, cameras: tuple[str, ...]):
        """-> future of ((V, H, W, 3) uint8 images, 15-value state)."""
        return self._pool.submit(self._scene, seed, task, size, cameras)

    def execute(self, seed: int, task: str | None, size: int, cameras: tuple[str, ...], actions):
        """-> future of ((T+1, V, H, W, 3) frames, s0, sT): the scene, then each action stepped."""
        return self._pool.submit(self._execute, seed, task, size, cameras, actions)

    def close(self) -> None:
        def shut():
            for env in self._envs.values():
                env.close()
            self._envs.clear()

        self._pool.submit(shut).result(30)
        self._pool.shutdown()


def demo_scene_spec(settings) -> tuple[int, tuple[str, ...]]:
    """(image size, cameras) of the scene the plan models see: the dynamics checkpoint's, else collection's."""
    from lorel.data.collect import CollectConfig

    default = (CollectConfig.image_size, tuple(CollectConfig.cameras))
    if not settings.dynamics_checkpoint:
        return default
    from lorel.core.checkpoint import CheckpointError, find_checkpoint, read_config

    try:
        cfg = read_config(find_checkpoint(settings.dynamics_checkpoint), "dynamics")
    except CheckpointError:
        return default  # the plan endpoint reports the broken checkpoint; the scene still renders
    cams = tuple(cfg.get("cameras") or default[1])
    return int((cfg.get("model") or {}).get("image_size") or default[0]), cams
