"""Episode metadata and its frames (a PNG sheet made from the MCAP file; see app.media)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, HTTPException, Path, Request
from fastapi.responses import FileResponse, Response
from sqlalchemy import bindparam, exists, select

from lorel.data.episode import EpisodeFileError

from ..deps import CallerDep, SettingsDep, StoreDep
from ..media import ensure_sheet
from ..models import Assignment, Episode
from ..schemas import EpisodeOut, Message
from .common import episode_out

router = APIRouter(prefix="/api/episodes", tags=["episodes"])
EpisodeId = Annotated[int, Path(ge=1, le=2**31 - 1)]
ERRORS = {401: {"model": Message}, 404: {"model": Message}}


_E = Episode.__table__.c
_EPISODE = select(_E.id, _E.dataset_id, _E.key, _E.path, _E.cameras, _E.num_frames, _E.num_steps, _E.frame_width,
                  _E.frame_height, _E.fps, _E.content_hash, _E.meta).where(_E.id == bindparam("ep"))
# Annotators only see episodes they were given: one statement, compiled once (frames are fetched per label).
_GIVEN = _EPISODE.where(exists().where(Assignment.__table__.c.episode_id == _E.id,
                                       Assignment.__table__.c.annotator_id == bindparam("me")))


def _visible(store, caller, episode_id: int):
    """The episode's row (fields as attributes); 404 alike for an unknown id and someone else's."""
    with store.engine.connect() as conn:
        stmt = _EPISODE if caller.is_admin else _GIVEN
        ep = conn.execute(stmt, {"ep": episode_id, "me": caller.user.id}).first()
    if ep is None:
        raise HTTPException(404, f"no episode {episode_id} for you")
    return ep


@router.get("/{episode_id}", response_model=EpisodeOut, responses=ERRORS)
def get_episode(episode_id: EpisodeId, caller: CallerDep, store: StoreDep, settings: SettingsDep) -> EpisodeOut:
    return episode_out(_visible(store, caller, episode_id), settings)


@router.get("/{episode_id}/frames.png", response_class=FileResponse,
            responses={200: {"content": {"image/png": {}}, "description": "frame sheet"},
                       304: {"description": "not modified"}, 410: {"model": Message}, **ERRORS})
def frames(episode_id: EpisodeId, caller: CallerDep, store: StoreDep, settings: SettingsDep, request: Request):
    """All frames of all cameras as one PNG: row = camera (episode order), column = frame."""
    ep = _visible(store, caller, episode_id)
    etag = f'"{ep.content_hash}"'
    headers = {"ETag": etag, "Cache-Control": "private, max-age=86400, immutable",
               "X-Frame-Layout": f"rows=cameras;cols=frames;tile={ep.frame_width}x{ep.frame_height}"}
    if request.headers.get("if-none-match") == etag:
        return Response(status_code=304, headers=headers)
    try:
        path = ensure_sheet(settings.cache_dir, ep.content_hash, ep.path)
    except EpisodeFileError as exc:
        raise HTTPException(410, f"episode {episode_id}: its file cannot be read ({exc.problem})") from exc
    return FileResponse(path, media_type="image/png", headers=headers)
