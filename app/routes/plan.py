"""POST /api/plan: an instruction and camera image(s) in, a CEM action plan out.

The dynamics and reward models load once when the app starts (router
lifespan), or on the first request when the app was started without running
its lifespan. Missing or broken checkpoints do not stop the service: the
endpoint answers 503 and says which `lorel` command makes the model. Planning
is CPU-bound, so it runs in a worker thread, one plan at a time.
"""

from __future__ import annotations

import base64
import binascii
import io
import json
import logging
import threading
import time
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from fastapi import APIRouter, HTTPException, Request
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from starlette.concurrency import run_in_threadpool

log = logging.getLogger("lorel.app.plan")

MAX_IMAGES = 8
MAX_PLAN_BODY = 4 * 1024 * 1024  # images in base64 outgrow the service's default body limit

TRAIN_DYNAMICS = "lorel dynamics train --snapshot SNAPSHOT --out data/checkpoints/dynamics-small"
TRAIN_REWARD = "lorel reward train --snapshot SNAPSHOT --out data/checkpoints/reward-small"


# -- bodies ------------------------------------------------------------------
class PlanOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")

    preset: Literal["sim", "robot"] = Field("sim", description="sim: 200 x 20 actions; robot: 48 x 5 actions")
    samples: int | None = Field(None, ge=2, le=2000, description="candidate sequences per iteration (M)")
    horizon: int | None = Field(None, ge=1, le=50, description="actions per sequence (H)")
    iterations: int | None = Field(None, ge=1, le=10)
    elite_frac: float | None = Field(None, gt=0.0, le=1.0)
    seed: int = Field(0, ge=0, le=2**31 - 1, description="same request and seed, same plan")


class PlanIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    instruction: str = Field(min_length=1, max_length=1000, description="what the robot should do")
    images: list[str] = Field(min_length=1, max_length=MAX_IMAGES,
                              description="current view, one base64 PNG/JPEG per camera (data: URLs accepted)")
    initial_images: list[str] | None = Field(None, min_length=1, max_length=MAX_IMAGES,
                                             description="the episode's first view for s0; default: images")
    options: PlanOptions = Field(default_factory=PlanOptions)


class PlanOut(BaseModel):
    actions: list[list[float]] = Field(description="(H, 5) actions in [-1, 1]: xyz delta, unused, gripper")
    predicted_reward: float = Field(description="R(s0, predicted final frame, instruction) of the plan")
    predicted_final_images: list[str] = Field(description="predicted last frame per camera, base64 PNG")
    iteration_best: list[float]
    models: dict[str, str] = Field(description="versions of the dynamics and reward models used")
    timing: dict[str, float] = Field(description="seconds: decode, plan (model/cost parts), total")
    options: dict


# -- models ------------------------------------------------------------------
@dataclass
class PlanModels:
    dynamics: object | None = None  # lorel.plan.LearnedDynamics
    reward: object | None = None  # lorel.reward.RewardScorer
    reward_version: str = ""
    problems: list[str] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)
    text_cache: dict = field(default_factory=dict)

    @property
    def ready(self) -> bool:
        return self.dynamics is not None and self.reward is not None and not self.problems


def _reward_version(config: dict) -> str:
    snap = config.get("snapshot")
    h = str(snap.get("content_hash", "") if isinstance(snap, dict) else config.get("snapshot_hash", ""))[:12]
    return f"{config.get('model_class', 'reward')}@step{config.get('step', '?')}" + (f"/snapshot:{h}" if h else "")


def load_plan_models(settings) -> PlanModels:
    """Both models from settings.dynamics_checkpoint / settings.reward_checkpoint; problems recorded, not raised."""
    import torch

    device = "cuda" if torch.cuda.is_available() else "cpu"
    pm = PlanModels()
    if not settings.dynamics_checkpoint:
        pm.problems.append(f"no dynamics model configured: train one with `{TRAIN_DYNAMICS}` and set "
                           "LOREL_DYNAMICS_CHECKPOINT to that folder")
    else:
        try:
            from lorel.plan.models import LearnedDynamics

            pm.dynamics = LearnedDynamics.from_checkpoint(settings.dynamics_checkpoint, device)
        except (ValueError, OSError) as exc:
            pm.problems.append(f"dynamics model {settings.dynamics_checkpoint} could not be loaded ({exc}); "
                               f"train one with `{TRAIN_DYNAMICS}`")
    if not settings.reward_checkpoint:
        pm.problems.append(f"no reward model configured: train one with `{TRAIN_REWARD}` and set "
                           "LOREL_REWARD_CHECKPOINT to that folder")
    else:
        try:
            from lorel.reward import load_reward

            pm.reward = load_reward(settings.reward_checkpoint, device=device, cache_dir=settings.cache_dir)
            pm.reward_version = _reward_version(pm.reward.config)
        except (ValueError, OSError, ImportError) as exc:
            pm.problems.append(f"reward model {settings.reward_checkpoint} could not be loaded ({exc}); "
                               f"train one with `{TRAIN_REWARD}`")
    if pm.dynamics is not None and pm.reward is not None:
        d, r = pm.dynamics, pm.reward
        if (d.views, d.image_size) != (r.views, r.image_size):
            pm.problems.append(f"the dynamics model sees {d.views} camera(s) at {d.image_size}px but the reward "
                               f"model {r.views} at {r.image_size}px; train both on the same snapshot")
    for p in pm.problems:
        log.warning("plan endpoint unavailable: %s", p)
    return pm


_load_lock = threading.Lock()


def _models(app) -> PlanModels:
    pm = getattr(app.state, "plan_models", None)
    if pm is None:
        with _load_lock:
            pm = getattr(app.state, "plan_models", None)
            if pm is None:
                pm = load_plan_models(app.state.settings)
                app.state.plan_models = pm
    return pm


@asynccontextmanager
async def _lifespan(app):
    await run_in_threadpool(_models, app)
    yield


router = APIRouter(tags=["plan"], lifespan=_lifespan)


# -- images ------------------------------------------------------------------
def _decode_image(data: bytes, where: str) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    try:
        im = Image.open(io.BytesIO(data))
        fmt = im.format
        if fmt not in ("PNG", "JPEG"):
            raise HTTPException(422, f"{where}: a {fmt or 'unknown'} image; send PNG or JPEG")
        im = im.convert("RGB")
    except (UnidentifiedImageError, OSError, ValueError) as exc:
        raise HTTPException(422, f"{where}: not a readable PNG or JPEG image ({exc.__class__.__name__})") from exc
    return np.asarray(im, np.uint8)


def _b64(s: str, where: str) -> bytes:
    if s.startswith("data:"):
        s = s.split(",", 1)[-1]
    try:
        return base64.b64decode(s, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise HTTPException(422, f"{where}: not valid base64") from exc


def _stack_views(images: list[np.ndarray], field_name: str, views: int, size: int) -> np.ndarray:
    if len(images) != views:
        raise HTTPException(422, f"{field_name}: got {len(images)} image(s), the models use {views} camera(s); "
                                 "send one image per camera")
    for i, im in enumerate(images):
        if im.shape[:2] != (size, size):
            raise HTTPException(422, f"{field_name}[{i}]: image is {im.shape[1]}x{im.shape[0]}, the models expect "
                                     f"{size}x{size}")
    return np.stack(images)


def _png_b64(img: np.ndarray) -> str:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    return base64.b64encode(buf.getvalue()).decode()


async def _parse(request: Request) -> tuple[PlanIn, list[bytes], list[bytes] | None]:
    """JSON (base64 images) or multipart (image files) -> validated body and raw image bytes."""
    ctype = request.headers.get("content-type", "")
    if ctype.startswith("multipart/form-data"):
        try:
            form = await request.form(max_files=2 * MAX_IMAGES, max_fields=20)
        except Exception as exc:  # malformed multipart
            raise HTTPException(422, f"unreadable multipart body ({exc})") from exc
        raw: dict = {"instruction": form.get("instruction"), "images": [], "initial_images": None}
        files = {"images": [], "initial_images": []}
        for key in files:
            for item in form.getlist(key):
                if isinstance(item, str):
                    raise HTTPException(422, f"{key}: send image files as form parts with a filename")
                files[key].append(await item.read())
        raw["images"] = ["-"] * len(files["images"])
        if files["initial_images"]:
            raw["initial_images"] = ["-"] * len(files["initial_images"])
        if form.get("options"):
            try:
                raw["options"] = json.loads(form.get("options"))
            except ValueError as exc:
                raise HTTPException(422, f"options: not JSON ({exc})") from exc
        raw = {k: v for k, v in raw.items() if v is not None}
        body = _validate(raw)
        return body, files["images"], files["initial_images"] or None
    try:
        raw = json.loads(await request.body())
    except ValueError as exc:
        raise HTTPException(422, f"body is not JSON ({exc}); send JSON or multipart/form-data") from exc
    body = _validate(raw)
    imgs = [_b64(s, f"images[{i}]") for i, s in enumerate(body.images)]
    init = [_b64(s, f"initial_images[{i}]") for i, s in enumerate(body.initial_images)] \
        if body.initial_images else None
    return body, imgs, init


def _validate(raw) -> PlanIn:
    if not isinstance(raw, dict):
        raise HTTPException(422, "body must be a JSON object")
    try:
        body = PlanIn.model_validate(raw)
    except ValidationError as exc:
        e = exc.errors()[0]
        where = ".".join(str(p) for p in e.get("loc", ()))
        raise HTTPException(422, f"{where}: {e.get('msg')}" if where else e.get("msg", "invalid body")) from exc
    if not body.instruction.strip():
        raise HTTPException(422, "instruction: must not be empty")
    return body


# -- route -------------------------------------------------------------------
_PLAN_BODY = {
    "required": True,
    "content": {
        "application/json": {"schema": PlanIn.model_json_schema(ref_template="#/components/schemas/{model}")},
        "multipart/form-data": {"schema": {
            "type": "object", "required": ["instruction", "images"],
            "properties": {
                "instruction": {"type": "string"},
                "images": {"type": "array", "items": {"type": "string", "format": "binary"}},
                "initial_images": {"type": "array", "items": {"type": "string", "format": "binary"}},
                "options": {"type": "string", "description": "PlanOptions as JSON"},
            }}},
    },
}


@router.post("/api/plan", response_model=PlanOut, max_body_size=MAX_PLAN_BODY,
             openapi_extra={"requestBody": _PLAN_BODY},
             responses={422: {"description": "bad instruction, image, camera count or options"},
                        503: {"description": "no trained model; the message names the command that trains one"}})
async def plan(request: Request) -> PlanOut:
    """Plan with CEM through the learned dynamics model, scored by the LOReL reward."""
    t0 = time.perf_counter()
    body, imgs, init = await _parse(request)
    pm = await run_in_threadpool(_models, request.app)
    if not pm.ready:
        raise HTTPException(503, "; ".join(pm.problems))
    views, size = pm.dynamics.views, pm.dynamics.image_size
    current = _stack_views([_decode_image(b, f"images[{i}]") for i, b in enumerate(imgs)], "images", views, size)
    first = _stack_views([_decode_image(b, f"initial_images[{i}]") for i, b in enumerate(init)], "initial_images",
                         views, size) if init else current
    from lorel.plan import PRESETS

    opts = body.options
    overrides = {k: v for k, v in opts.model_dump().items() if k not in ("preset", "seed") and v is not None}
    try:
        cfg = PRESETS[opts.preset].with_options(**overrides)
    except ValueError as exc:
        raise HTTPException(422, f"options: {exc}") from exc
    decode_s = time.perf_counter() - t0
    result = await run_in_threadpool(_run_plan, pm, body.instruction.strip(), current, first, cfg, opts.seed)
    return PlanOut(
        actions=[[round(float(x), 6) for x in row] for row in result.actions],
        predicted_reward=float(result.score),
        predicted_final_images=[_png_b64(v) for v in result.final_frame],
        iteration_best=[float(x) for x in result.iteration_best],
        models={"dynamics": pm.dynamics.version, "reward": pm.reward_version},
        timing={"decode_s": round(decode_s, 4), "plan_s": round(result.timing["total_s"], 4),
                "model_s": round(result.timing["model_s"], 4), "cost_s": round(result.timing["cost_s"], 4),
                "total_s": round(time.perf_counter() - t0, 4)},
        options={**result.config, "preset": opts.preset, "seed": opts.seed},
    )


def _run_plan(pm: PlanModels, instruction: str, current: np.ndarray, first: np.ndarray, cfg, seed: int):
    from lorel.plan import LorelRewardCost, Observation, Planner

    with pm.lock:
        cost = pm.text_cache.get(instruction)
        if cost is None:
            cost = LorelRewardCost(pm.reward, instruction, pm.reward_version)
            if len(pm.text_cache) > 1000:
                pm.text_cache.clear()
            pm.text_cache[instruction] = cost
        planner = Planner(pm.dynamics, cost, cfg, device=pm.dynamics.device)
        return planner.plan(Observation(current), Observation(first), seed=seed, config=cfg)
