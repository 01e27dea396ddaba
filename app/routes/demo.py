"""The try page's simulation routes (/try): a demo scene to plan from, and a plan executed in the simulator.

A demo and simulation feature, not robot control: the scene is lorel.envs' tabletop at a seed (and optionally a
task's start), and executing a plan replays its actions there, so the page can put the frame the dynamics
model predicted beside the frame the simulator reaches. The rollout is also a VP9 WebM (lorel/data/video.py),
cached by the content of the request, so the same plan from the same scene is one file. The page gets its
plan from POST /api/plan like any client; these routes take the same planner (or admin) token.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
from contextlib import asynccontextmanager
from typing import Annotated

import numpy as np
from fastapi import APIRouter, HTTPException, Path, Query, Request
from fastapi.responses import FileResponse
from pydantic import BaseModel, ConfigDict, Field, field_validator

from ..demo import DemoSimulator, demo_scene_spec
from ..deps import PlannerDep, SettingsDep
from .plan import _png_b64

MAX_ACTIONS = 200
SEED_MAX = 2**31 - 1
ACTION_DIM = 5


def _simulator(app) -> DemoSimulator:
    sim = getattr(app.state, "demo_simulator", None)
    if sim is None:
        sim = app.state.demo_simulator = DemoSimulator()
    return sim


@asynccontextmanager
async def _lifespan(app):
    yield
    sim = getattr(app.state, "demo_simulator", None)
    if sim is not None:
        app.state.demo_simulator = None
        await asyncio.to_thread(sim.close)


router = APIRouter(prefix="/api/demo", tags=["demo"], lifespan=_lifespan)


def _tasks():
    from lorel.envs import TASKS

    return TASKS


def _check_task(task: str | None) -> str | None:
    if task in (None, ""):
        return None
    if task not in _tasks():
        raise HTTPException(422, f"task: {task!r} is not a task; choose one of {', '.join(_tasks())} or none")
    return task


class SceneOut(BaseModel):
    seed: int
    task: str | None
    cameras: list[str]
    image_size: int
    images: list[str] = Field(description="the scene's first view, one base64 PNG per camera (send to /api/plan)")
    tasks: dict[str, str] = Field(description="task name -> its instruction (scenes can start from a task)")
    examples: list[str] = Field(description="instructions to try")


# A task's instruction and a rephrasing of it: the paper's point is that the reward reads language.
EXAMPLES = ["open drawer", "close the drawer", "turn faucet left", "turn the faucet right", "move black mug right",
            "push the white mug down"]


@router.get("/scene", response_model=SceneOut, responses={401: {"description": "no or unknown token"},
                                                          422: {"description": "unknown task"}})
async def scene(request: Request, caller: PlannerDep, settings: SettingsDep,
                seed: Annotated[int, Query(ge=0, le=SEED_MAX)] = 0,
                task: Annotated[str | None, Query(max_length=60, description="a task's start; none: a random "
                                                                             "layout")] = None) -> SceneOut:
    """The demo scene at ``seed``: the tabletop the plan models were trained on, rendered as they see it."""
    task = _check_task(task)
    size, cams = demo_scene_spec(settings)
    images, _ = await asyncio.wrap_future(_simulator(request.app).scene(seed, task, size, cams))
    return SceneOut(seed=seed, task=task, cameras=list(cams), image_size=size, images=[_png_b64(v) for v in images],
                    tasks={k: t.instruction for k, t in _tasks().items()}, examples=EXAMPLES)


Action = Annotated[list[Annotated[float, Field(ge=-1.0, le=1.0)]], Field(min_length=ACTION_DIM,
                                                                        max_length=ACTION_DIM)]


class ExecuteIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    seed: int = Field(0, ge=0, le=SEED_MAX)
    task: str | None = Field(None, max_length=60)
    actions: list[Action] = Field(min_length=1, max_length=MAX_ACTIONS, description="(H, 5) actions, e.g. a plan's")
    instruction: str | None = Field(None, max_length=1000, description="to say whether it names a task that "
                                                                      "succeeded")

    @field_validator("task")
    @classmethod
    def _task(cls, v):
        if v not in (None, "") and v not in _tasks():
            raise ValueError(f"{v!r} is not a task; choose one of {', '.join(_tasks())} or none")
        return v or None


class TaskOutcome(BaseModel):
    task: str
    instruction: str
    progress: float = Field(description="how far the task's value moved in its direction")
    success: bool


class ExecuteOut(BaseModel):
    frames: int
    final_images: list[str] = Field(description="the frame the simulator reached, one base64 PNG per camera")
    video: str = Field(description="URL of the rollout as a VP9 WebM (same token)")
    simulator_label: str = Field(description="the procedural label of what changed (lorel/data/labels.py)")
    outcomes: list[TaskOutcome]
    instruction_task: str | None = Field(description="the task whose instruction is the one given, if any")
    sim_s: float


def _video_name(body: ExecuteIn, size: int, cams, fps: float) -> str:
    acts = np.asarray(body.actions, np.float32)
    key = json.dumps({"seed": body.seed, "task": body.task, "size": size, "cameras": list(cams), "fps": fps})
    return hashlib.sha256(key.encode() + acts.tobytes()).hexdigest()[:32]


@router.post("/execute", response_model=ExecuteOut,
             responses={401: {"description": "no or unknown token"}, 422: {"description": "bad actions or task"}})
async def execute(request: Request, body: ExecuteIn, caller: PlannerDep, settings: SettingsDep) -> ExecuteOut:
    """Run ``actions`` in the simulator from the demo scene (seed, task): what the plan really does there."""
    import time

    from lorel.data.labels import procedural_label
    from lorel.data.video import tile, write_webm

    size, cams = demo_scene_spec(settings)
    t0 = time.perf_counter()
    frames, s0, s_t = await asyncio.wrap_future(
        _simulator(request.app).execute(body.seed, body.task, size, cams, body.actions))
    sim_s = time.perf_counter() - t0
    name = _video_name(body, size, cams, settings.playback_fps)
    out = _video_path(settings, name)
    if not out.is_file():
        views = [frames[:, v] for v in range(frames.shape[1])]
        await asyncio.to_thread(write_webm, out, tile(views), settings.playback_fps)
    said = " ".join((body.instruction or "").lower().split())
    outcomes = [TaskOutcome(task=k, instruction=t.instruction, progress=round(t.progress(s0, s_t), 5),
                            success=t.success(s0, s_t)) for k, t in _tasks().items()]
    return ExecuteOut(frames=len(frames), final_images=[_png_b64(v) for v in frames[-1]],
                      video=f"/api/demo/videos/{name}.webm", simulator_label=procedural_label(s0, s_t, body.seed),
                      outcomes=outcomes, instruction_task=next((o.task for o in outcomes if o.instruction == said), None),
                      sim_s=round(sim_s, 4))


def _video_path(settings, name: str):
    return settings.cache_dir / "demo-videos" / f"{name}.webm"


@router.get("/videos/{name}.webm", response_class=FileResponse,
            responses={200: {"content": {"video/webm": {}}, "description": "an executed plan, VP9 WebM"},
                       401: {"description": "no or unknown token"}, 404: {"description": "no such video"}})
def video(name: Annotated[str, Path(pattern=r"^[0-9a-f]{32}$")], caller: PlannerDep, settings: SettingsDep):
    """A rollout POST /api/demo/execute wrote (cameras tiled, the playback rate of the annotator page)."""
    path = _video_path(settings, name)
    if not path.is_file():
        raise HTTPException(404, f"no demo video {name}; POST /api/demo/execute makes it")
    return FileResponse(path, media_type="video/webm", headers={"Cache-Control": "private, max-age=86400, immutable"},
                        content_disposition_type="inline")
