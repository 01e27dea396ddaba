"""Admin: the service settings an admin may see (database URL without its password)."""

from __future__ import annotations

from ...db import redacted
from ...deps import AdminDep, SettingsDep
from ...schemas import ConfigOut
from .base import ERRORS, admin_router

router = admin_router()


@router.get("/config", response_model=ConfigOut, responses=ERRORS)
def config(_: AdminDep, settings: SettingsDep) -> ConfigOut:
    return ConfigOut(annotations_per_episode=settings.annotations_per_episode, lease_seconds=settings.lease_seconds,
                     nothing_phrases=settings.nothing_phrases, max_instruction_chars=settings.max_instruction_chars,
                     database=redacted(settings.database_url))

