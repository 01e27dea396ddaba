"""POST /api/plan: an instruction and camera image(s) in, a CEM action plan out.

A thin route over app/plan_service.py, which owns the models, their versions and the planner's
worker thread. The order of the checks is the point: the caller's planner token, then whether
the models are loaded, then a free slot in the plan queue (429 with Retry-After when there is
none), and only then is the body read; image sizes are read from the PNG/JPEG header and refused
before any pixel is decoded; planner options are bounded by the service's settings. Missing or
broken checkpoints do not stop the service: the endpoint answers 503 and says which `lorel`
command makes the model.
"""

from __future__ import annotations

import asyncio
import base64
import binascii
import io
import json
import logging
import math
import time
from contextlib import asynccontextmanager
from typing import Literal

import numpy as np
from fastapi import APIRouter, HTTPException, Request, Response
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator
from starlette.concurrency import run_in_threadpool

from ..deps import PlannerDep
from ..plan_service import PlanCancelled, PlanFailed, PlanJob, PlanService, QueueFull

log = logging.getLogger("lorel.app.plan")

MAX_IMAGES = 8
MAX_PLAN_BODY = 4 * 1024 * 1024  # images in base64 outgrow the service's default body limit
DISCONNECT_POLL_S = 0.25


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
    hand: list[float] | None = Field(None, min_length=3, max_length=3,
                                     description="the hand's measured position (x, y, z in metres, the simulator's "
                                     "world frame), if the robot knows it: a hand-walk dynamics model (`lorel "
                                     "dynamics train --preset walk`) starts its walk there rather than at its "
                                     "estimate from the image; other models ignore it")
    options: PlanOptions = Field(default_factory=PlanOptions)

    @field_validator("hand")
    @classmethod
    def _finite(cls, v):
        if v is not None and not all(math.isfinite(x) for x in v):
            raise ValueError("must be 3 finite numbers (metres)")
        return v


class PlanOut(BaseModel):
    actions: list[list[float]] = Field(description="(H, 5) actions in [-1, 1]: xyz delta, unused, gripper")
    predicted_reward: float = Field(description="R(s0, predicted final frame, instruction) of the plan")
    predicted_final_images: list[str] = Field(description="predicted last frame per camera, base64 PNG")
    iteration_best: list[float]
    models: dict[str, str] = Field(description="versions of the dynamics and reward models used")
    timing: dict[str, float] = Field(description="seconds: decode, plan (model/cost parts), total")
    options: dict


# -- the service ------------------------------------------------------------
def plan_service(app) -> PlanService:
    svc = getattr(app.state, "plan_service", None)
    if svc is None:
        svc = app.state.plan_service = PlanService(app.state.settings)
    return svc


@asynccontextmanager
async def _lifespan(app):
    svc = plan_service(app)
    await run_in_threadpool(svc.models)
    yield
    await run_in_threadpool(svc.close)


router = APIRouter(tags=["plan"], lifespan=_lifespan)


# -- images ------------------------------------------------------------------
def _decode_image(data: bytes, where: str, size: int) -> np.ndarray:
    """PIL's open reads only the header (PNG IHDR, JPEG SOF): format and size are checked before the
    pixels are decoded, so a small file that claims 9000x9000 pixels costs nothing."""
    from PIL import Image, UnidentifiedImageError

    try:
        im = Image.open(io.BytesIO(data))
        fmt = im.format
        if fmt not in ("PNG", "JPEG"):
            raise HTTPException(422, f"{where}: a {fmt or 'unknown'} image; send PNG or JPEG")
        if im.size != (size, size):
            raise HTTPException(422, f"{where}: image is {im.size[0]}x{im.size[1]}, the models expect {size}x{size}")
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


def _views(raw: list[bytes], field_name: str, views: int, size: int) -> np.ndarray:
    if len(raw) != views:
        raise HTTPException(422, f"{field_name}: got {len(raw)} image(s), the models use {views} camera(s); "
                                 "send one image per camera")
    return np.stack([_decode_image(b, f"{field_name}[{i}]", size) for i, b in enumerate(raw)])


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
        for key in ("options", "hand"):  # JSON-valued form fields
            if form.get(key):
                try:
                    raw[key] = json.loads(form.get(key))
                except ValueError as exc:
                    raise HTTPException(422, f"{key}: not JSON ({exc})") from exc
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
                "hand": {"type": "string", "description": "the hand's measured position as a JSON list [x, y, z]"},
            }}},
    },
}


def _bounded_config(opts: PlanOptions, settings):
    from lorel.plan import PRESETS

    overrides = {k: v for k, v in opts.model_dump().items() if k not in ("preset", "seed") and v is not None}
    try:
        cfg = PRESETS[opts.preset].with_options(**overrides)
    except ValueError as exc:
        raise HTTPException(422, f"options: {exc}") from exc
    for name, limit in (("samples", settings.plan_max_samples), ("horizon", settings.plan_max_horizon),
                        ("iterations", settings.plan_max_iterations)):
        if getattr(cfg, name) > limit:
            raise HTTPException(422, f"options.{name}: {getattr(cfg, name)} is above this service's limit of {limit} "
                                     f"(LOREL_PLAN_MAX_{name.upper()})")
    return cfg


@router.post("/api/plan", response_model=PlanOut, max_body_size=MAX_PLAN_BODY,
             openapi_extra={"requestBody": _PLAN_BODY},
             responses={401: {"description": "no or unknown token"},
                        403: {"description": "the token is not a planner's or an admin's"},
                        422: {"description": "bad instruction, image, camera count or options"},
                        429: {"description": "the plan queue is full; Retry-After says when to try again"},
                        500: {"description": "the planner failed; the message says how"},
                        503: {"description": "no trained model; the message names the command that trains one"}})
async def plan(request: Request, caller: PlannerDep) -> PlanOut:
    """Plan with CEM through the learned dynamics model, scored by the LOReL reward."""
    t0 = time.perf_counter()
    svc = plan_service(request.app)
    pm = svc.models() if svc.loaded else await run_in_threadpool(svc.models)
    if not pm.ready:
        raise HTTPException(503, "; ".join(pm.problems))
    try:
        svc.admit()
    except QueueFull as exc:
        raise HTTPException(429, str(exc), headers={"Retry-After": str(exc.retry_after)}) from exc
    try:
        body, imgs, init = await _parse(request)
        views, size = pm.views, pm.image_size
        current = _views(imgs, "images", views, size)
        first = _views(init, "initial_images", views, size) if init else current
        opts = body.options
        cfg = _bounded_config(opts, svc.settings)
        job = PlanJob(body.instruction.strip(), current, first, cfg, opts.seed,
                      hand=None if body.hand is None else np.asarray(body.hand, np.float32))
        decode_s = time.perf_counter() - t0
    except BaseException:
        svc.release()
        raise
    waiting = asyncio.wrap_future(svc.submit(job))
    waiting.add_done_callback(lambda f: f.cancelled() or f.exception())  # a dropped job's error is expected
    while not (await asyncio.wait({waiting}, timeout=DISCONNECT_POLL_S))[0]:
        if await request.is_disconnected():
            job.cancel()
            log.info("plan dropped: the client went away")
            return Response(status_code=499)
    try:
        result = waiting.result()
    except PlanCancelled:  # only a job whose client went away is cancelled
        return Response(status_code=499)
    except PlanFailed as exc:
        raise HTTPException(500, f"planning failed: {exc}") from exc
    return PlanOut(
        actions=[[round(float(x), 6) for x in row] for row in result.actions],
        predicted_reward=float(result.score),
        predicted_final_images=[_png_b64(v) for v in result.final_frame],
        iteration_best=[float(x) for x in result.iteration_best],
        models=pm.versions,
        timing={"decode_s": round(decode_s, 4), "plan_s": round(result.timing["total_s"], 4),
                "model_s": round(result.timing["model_s"], 4), "cost_s": round(result.timing["cost_s"], 4),
                "total_s": round(time.perf_counter() - t0, 4)},
        options={**result.config, "preset": opts.preset, "seed": opts.seed},
    )


@router.get("/api/plan/status", responses={401: {"description": "no or unknown token"}})
async def plan_status(request: Request, caller: PlannerDep) -> dict:
    """Queue capacity and use, and counts of completed, cancelled, failed and refused plans."""
    return plan_service(request.app).status()
