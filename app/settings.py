"""One settings object for the service; every field can be set with a LOREL_* environment variable."""

from __future__ import annotations

import datetime as dt
from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

# Phrases an annotator types when the robot did nothing; the admin filter flags labels containing them.
DEFAULT_NOTHING_PHRASES = [
    "nothing", "do nothing", "did nothing", "no movement", "didn't move", "did not move", "doesn't move",
    "does not move", "no change", "stayed still", "stays still", "not moving", "idle", "no action",
    "can't tell", "cannot tell", "unclear",
]

REPO_ROOT = Path(__file__).resolve().parent.parent


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="LOREL_", extra="ignore")

    data_dir: Path = Path("data")
    database_url: str = Field("", description="SQLAlchemy URL; empty means a SQLite file data_dir/lorel.db")
    async_driver: Literal["auto", "asyncpg", "psycopg"] = Field(
        "auto", description="PostgreSQL driver of the annotators' hot routes (next, frames, submit; the rest use "
                            "the URL's own): auto is asyncpg where it is installed, 16-19 % less server CPU a "
                            "label than psycopg's async driver (benchmarks/label_cpu.py), else psycopg")
    episodes_root: Path | None = Field(None, description="ingested folders must lie under it; default "
                                                         "data_dir/episodes")
    sqlite_synchronous: Literal["FULL", "EXTRA", "NORMAL"] = Field(
        "FULL", description="SQLite PRAGMA synchronous: FULL makes an acknowledged label survive power loss; "
                            "NORMAL only a process kill (docs/service-integrity.md)")
    annotations_per_episode: int = Field(2, ge=1, le=100)
    lease_seconds: float = Field(300.0, gt=0)
    nothing_phrases: list[str] = Field(default_factory=lambda: list(DEFAULT_NOTHING_PHRASES))
    max_body_bytes: int = Field(64 * 1024, ge=1024)
    max_instruction_chars: int = Field(1000, ge=10, le=100_000)
    playback_fps: float = Field(8.0, gt=0, description="frames per second at 1x in the annotator player")
    reward_checkpoint: Path | None = None
    dynamics_checkpoint: Path | None = None
    # POST /api/plan: plans queued or running at once (more get 429), and the largest plan a caller may ask for
    plan_queue_size: int = Field(4, ge=1, le=1000)
    plan_max_samples: int = Field(400, ge=2, le=100_000, description="CEM candidates per iteration (M)")
    plan_max_horizon: int = Field(30, ge=1, le=200, description="actions per candidate (H)")
    plan_max_iterations: int = Field(5, ge=1, le=50)
    plan_threads: int | None = Field(None, ge=1, le=256, description="torch threads of the planner (default: torch's)")
    plan_precision: Literal["auto", "bf16", "fp32"] = Field(
        "auto", description="arithmetic of the planner's networks: auto (bf16 where the hardware has it), bf16, fp32")
    plan_compile: bool = Field(
        False, description="torch.compile the planner's networks when the planner process starts, and plan once "
                           "before the first request (tens of seconds at start). A compiled plan runs on torch's "
                           "threads, not split over worker threads: on the project's 2-core CPU a 200x20x3 plan took "
                           "0.29 s compiled against 0.25 s eager bf16 at the planner's passive waits, results/speed)")
    plan_nice: int = Field(19, ge=0, le=19, description="niceness of the planner process (annotators go first)")
    queue_order: Literal["default", "informative"] = Field(
        "default", description="informative: serve first the episodes with the highest priority from "
                               "`lorel qc priorities` (a study's label_order overrides it)")
    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    public_url: str = Field("", description="base URL printed in sign-in links; default http://host:port")
    web_dir: Path = REPO_ROOT / "web"
    # Sign-in tokens end after these; a crowd session is one sitting, a user link lasts a project's month.
    user_token_days: float = Field(30.0, gt=0, le=3650)
    crowd_token_hours: float = Field(24.0, gt=0, le=24 * 365)
    # Crowd study links (docs/service.md): a new identity's first lease is short, and new sessions per client
    # address are rate limited (per service process).
    crowd_first_lease_seconds: float = Field(90.0, gt=0)
    crowd_sessions_per_minute: float = Field(20.0, gt=0)
    crowd_sessions_burst: int = Field(20, ge=1)
    migrate_on_start: bool = Field(False, description="upgrade the schema when the app starts (serve does it anyway)")

    @field_validator("nothing_phrases")
    @classmethod
    def _phrases(cls, v: list[str]) -> list[str]:
        return [p.strip().lower() for p in v if p.strip()]

    @model_validator(mode="after")
    def _default_url(self):
        if not self.database_url:
            self.database_url = f"sqlite:///{(self.data_dir / 'lorel.db').resolve()}"
        return self

    @property
    def is_sqlite(self) -> bool:
        return self.database_url.startswith("sqlite")

    @property
    def exports_dir(self) -> Path:
        return self.data_dir / "exports"

    @property
    def cache_dir(self) -> Path:
        return self.data_dir / "cache"

    @property
    def user_token_lifetime(self) -> dt.timedelta:
        return dt.timedelta(days=self.user_token_days)

    @property
    def crowd_token_lifetime(self) -> dt.timedelta:
        return dt.timedelta(hours=self.crowd_token_hours)

    @property
    def ingest_root(self) -> Path:
        return (self.episodes_root or self.data_dir / "episodes").resolve()

    def base_url(self) -> str:
        if self.public_url:
            return self.public_url.rstrip("/")
        host = "127.0.0.1" if self.host in ("0.0.0.0", "::", "") else self.host
        return f"http://{host}:{self.port}"


@lru_cache
def get_settings() -> Settings:
    return Settings()
