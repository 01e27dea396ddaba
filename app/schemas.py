"""Request and response bodies of the JSON API (what the OpenAPI schema shows)."""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, StrictBool

from .export import ExportFilters

# Bounded so that fuzzed or hostile input is refused by validation, never by the database.
Name = Field(min_length=1, max_length=100, pattern=r"^[A-Za-z0-9][A-Za-z0-9 ._@-]*$")


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Message(BaseModel):
    detail: str


class UserOut(BaseModel):
    id: int
    name: str
    role: str
    platform: str | None = None
    external_worker_id: str | None = None


class ProgressOut(BaseModel):
    done: int = Field(description="episodes this annotator has labelled (in the study, when signed in by one)")
    goal: int | None = Field(None, description="episodes the study asks of each worker")
    available: int = Field(description="episodes this annotator could still be given")
    completion_code: str | None = Field(None, description="shown once done reaches the goal")


class MeOut(BaseModel):
    user: UserOut
    progress: ProgressOut
    annotations_per_episode: int
    max_instruction_chars: int


class EpisodeOut(BaseModel):
    id: int
    dataset_id: int
    key: str
    cameras: list[str]
    num_frames: int
    num_steps: int
    frame_width: int
    frame_height: int
    fps: float = Field(description="recording rate of the episode file")
    playback_fps: float = Field(description="frames per second at 1x speed in the player")
    frames_url: str = Field(description="PNG sheet: one row per camera, one column per frame")
    source_resolution: dict[str, list[int]] | None = Field(
        None, description="camera -> [width, height] of the recorded images, where the episode kept them")
    source_url: str | None = Field(None, description="one recorded image: fill in {camera} and {frame}")
    video_url: str = Field(description="the episode as a WebM (VP9) video, cameras tiled")


class TaskOut(BaseModel):
    assignment_id: int
    lease_expires_at: dt.datetime
    resumed: bool
    episode: EpisodeOut


class NextTaskIn(Strict):
    dataset_id: int | None = Field(None, ge=1, le=2**31 - 1)
    external_assignment_id: str | None = Field(None, max_length=200)


class NextTaskOut(BaseModel):
    task: TaskOut | None
    progress: ProgressOut
    message: str | None = None


class SubmitIn(Strict):
    instruction: str = Field("", max_length=100_000,
                             description="the command the robot carried out, as typed (may be empty with a flag)")
    did_nothing: StrictBool = False
    cant_tell: StrictBool = False


class AnnotationOut(BaseModel):
    id: int
    episode_id: int
    annotator_id: int
    instruction: str
    did_nothing: bool
    cant_tell: bool
    source: str
    created_at: dt.datetime
    duplicate: bool = Field(False, description="true when this repeats an earlier identical submit")


class SubmitOut(BaseModel):
    annotation: AnnotationOut
    progress: ProgressOut


class CrowdSessionIn(Strict):
    study: str = Field(min_length=1, max_length=200, description="the study key from the study link")
    worker_id: str = Field(min_length=1, max_length=200, pattern=r"^[A-Za-z0-9_.:@-]+$")
    assignment_id: str | None = Field(None, max_length=200)
    secret: str | None = Field(None, max_length=200,
                               description="the secret this worker id got at its first visit (required after it)")


class CrowdSessionOut(BaseModel):
    token: str
    secret: str | None = Field(None, description="first visit only: keep it; later sessions of this worker id "
                                                 "must send it")
    user: UserOut
    study: str
    platform: str
    goal: int


# --- admin ---------------------------------------------------------------------------------------------------

class DatasetOut(BaseModel):
    id: int
    name: str
    description: str
    open_for_labelling: bool
    created_at: dt.datetime
    episodes: int
    complete: int
    live_leases: int
    procedural_labels: int
    by_human_labels: dict[str, int] = Field(description="episodes with 0, 1, ... human labels")


class DatasetIn(Strict):
    name: str = Name
    description: str = Field("", max_length=2000)


class DatasetPatch(Strict):
    open_for_labelling: StrictBool


class IngestIn(Strict):
    folder: str = Field(min_length=1, max_length=500, description="folder of .mcap files, relative to the data dir")
    procedural_labels: StrictBool = False


class IngestOut(BaseModel):
    dataset: str
    dataset_id: int
    files: int
    added: int
    already_present: int
    procedural_labels_added: int
    problems: list[str] = Field(description="the first 50 files that were skipped, with the reason")
    problems_total: int = Field(description="how many files were skipped in all")


class AdminAnnotationOut(BaseModel):
    id: int
    episode_id: int
    episode_key: str
    dataset_id: int
    annotator_id: int
    annotator: str
    instruction: str
    did_nothing: bool
    cant_tell: bool
    nothing_phrase: bool
    source: str
    excluded: bool
    time_spent_ms: int | None
    created_at: dt.datetime


class AnnotationPage(BaseModel):
    total: int
    items: list[AdminAnnotationOut]


class ReviewIn(Strict):
    action: Literal["exclude", "restore"]
    ids: list[Annotated[int, Field(ge=1, le=2**31 - 1)]] = Field(min_length=1, max_length=10_000)
    reason: str = Field(min_length=1, max_length=1000)
    free_slot: StrictBool = Field(True, description="exclude: give the episode's slot back so that another "
                                                    "annotator labels it (false: the episode keeps it)")


class ReviewOut(BaseModel):
    action: str
    changed: int
    unchanged: int
    slots_freed: int = Field(description="episodes offered to annotators again by this exclusion")
    slots_retaken: int = Field(description="freed slots this restore took back")


class ReviewRecord(BaseModel):
    id: int
    annotation_id: int
    admin: str | None
    action: str
    reason: str
    created_at: dt.datetime


class InstructionCount(BaseModel):
    instruction: str
    count: int


class AnnotatorStats(BaseModel):
    annotator_id: int
    annotator: str
    role: str
    platform: str | None
    labels: int
    did_nothing: int
    cant_tell: int
    excluded: int
    median_time_s: float | None


class AgreementLabel(BaseModel):
    annotation_id: int
    annotator: str
    instruction: str
    did_nothing: bool
    cant_tell: bool


class AgreementOut(BaseModel):
    episode_id: int
    episode_key: str
    similarity: float = Field(description="mean pairwise cosine similarity of the label embeddings")
    labels: list[AgreementLabel]


class UserIn(Strict):
    name: str = Name
    role: Literal["annotator", "admin"] = "annotator"


class UserTokenOut(BaseModel):
    user: UserOut
    token: str
    sign_in_url: str


class AdminUserOut(UserOut):
    active: bool
    labels: int


class RevokeOut(BaseModel):
    revoked_tokens: int


class StudyIn(Strict):
    name: str = Name
    platform: Literal["mturk", "prolific", "other"] = "prolific"
    dataset_id: int | None = Field(None, ge=1, le=2**31 - 1)
    episodes_per_worker: int = Field(10, ge=1, le=10_000)
    max_participants: int = Field(100, ge=1, le=1_000_000, description="new worker ids beyond this are refused")
    completion_code: str | None = Field(None, min_length=1, max_length=100, pattern=r"^[A-Za-z0-9_-]+$")


class StudyOut(BaseModel):
    id: int
    name: str
    platform: str
    dataset_id: int | None
    episodes_per_worker: int
    max_participants: int
    participants: int
    completion_code: str
    active: bool


class StudyKeyOut(BaseModel):
    study: StudyOut
    key: str
    link: str = Field(description="annotator page URL for the platform; it appends the worker parameters")


class ExportIn(Strict):
    dataset_id: int = Field(ge=1, le=2**31 - 1)
    name: str | None = Field(None, min_length=1, max_length=100, pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]*$",
                             description="folder name under the data dir's exports/; default dataset-time")
    filters: ExportFilters = Field(default_factory=ExportFilters)


class ExportOut(BaseModel):
    id: int
    dataset_id: int
    created_by: str
    created_at: dt.datetime
    path: str
    filters: dict
    counts: dict
    content_hash: str


class ConfigOut(BaseModel):
    annotations_per_episode: int
    lease_seconds: float
    nothing_phrases: list[str]
    max_instruction_chars: int
    database: str
