"""What the admin route modules share: the prefix, error responses, id parameters, text normalisation."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query
from fastapi import Path as PathParam

from ...schemas import Message

ERRORS = {401: {"model": Message}, 403: {"model": Message}, 404: {"model": Message}, 409: {"model": Message}}
Id = Annotated[int, PathParam(ge=1, le=2**31 - 1)]
OptId = Annotated[int | None, Query(ge=1, le=2**31 - 1)]


def admin_router() -> APIRouter:
    return APIRouter(prefix="/api/admin", tags=["admin"])


