"""Episode metadata and its frames (a PNG sheet made from the MCAP file; see app.media)."""

from __future__ import annotations

from collections import namedtuple
from typing import Annotated

import anyio.to_thread
from fastapi import APIRouter, HTTPException, Path, Request
from fastapi.responses import Response
from sqlalchemy import and_, bindparam, exists, or_, select

from lorel.data.episode import EpisodeFileError

from ..deps import Caller, SettingsDep, StoreDep, TokenDep, unauthorized
from ..media import sheet_bytes, sheet_in_memory
from ..models import Annotator, Assignment, Episode, Token
from ..schemas import EpisodeOut, Message
from ..users import TOKEN_COLUMNS, TOKEN_JOIN, caller_from_row, hash_token, token_ok
from .common import episode_out

router = APIRouter(prefix="/api/episodes", tags=["episodes"])
EpisodeId = Annotated[int, Path(ge=1, le=2**31 - 1)]
ERRORS = {401: {"model": Message}, 404: {"model": Message}}


_E, _As, _A = Episode.__table__.c, Assignment.__table__.c, Annotator.__table__.c
_EPISODE_COLUMNS = (_E.id, _E.dataset_id, _E.key, _E.path, _E.cameras, _E.num_frames, _E.num_steps, _E.frame_width,
                    _E.frame_height, _E.fps, _E.content_hash, _E.meta)
EpisodeRow = namedtuple("EpisodeRow", [c.name for c in _EPISODE_COLUMNS])
# Who calls, and the episode if they may see it (an admin any, an annotator those they were given), in one
# statement compiled once: frames are fetched once per label, and a sign-in of its own cost a connection and a
# round trip more.
_VISIBLE = (select(*TOKEN_COLUMNS, *_EPISODE_COLUMNS)
            .select_from(TOKEN_JOIN.outerjoin(Episode.__table__, and_(
                _E.id == bindparam("ep"),
                or_(_A.role == "admin", exists().where(_As.episode_id == _E.id, _As.annotator_id == _A.id)))))
            .where(Token.__table__.c.token_hash == bindparam("h")))


def visible(store, token: str, episode_id: int) -> tuple[Caller, EpisodeRow]:
    """The caller and the episode's row; 401 for a token that does not sign in, 404 alike for an unknown id and
    someone else's."""
    if not token_ok(token):
        raise unauthorized()
    with store.quick_read() as conn:
        return _visible_row(_visible_query(conn, token, episode_id), episode_id)


async def visible_async(store, token: str, episode_id: int) -> tuple[Caller, EpisodeRow]:
    """visible() from a coroutine (the frames route: no thread hand-off on PostgreSQL, app.db.Store.run_read)."""
    if not token_ok(token):
        raise unauthorized()
    return _visible_row(await store.run_read(_visible_query, token, episode_id), episode_id)


def _visible_query(conn, token: str, episode_id: int):
    return conn.execute(_VISIBLE, {"ep": episode_id, "h": hash_token(token)}).first()


def _visible_row(row, episode_id: int) -> tuple[Caller, EpisodeRow]:
    found = None if row is None else caller_from_row(row)
    if found is None:
        raise unauthorized()
    ep = row[len(TOKEN_COLUMNS):]
    if ep[0] is None:
        raise HTTPException(404, f"no episode {episode_id} for you")
    return Caller(*found), EpisodeRow(*ep)


@router.get("/{episode_id}", response_model=EpisodeOut, responses=ERRORS)
def get_episode(episode_id: EpisodeId, token: TokenDep, store: StoreDep, settings: SettingsDep) -> EpisodeOut:
    return episode_out(visible(store, token, episode_id)[1], settings)


SHEET_CACHE = "private, max-age=86400, immutable"


@router.get("/{episode_id}/frames.png", response_class=Response,
            responses={200: {"content": {"image/png": {}}, "description": "frame sheet"},
                       304: {"description": "not modified"}, 410: {"model": Message}, **ERRORS})
async def frames(episode_id: EpisodeId, token: TokenDep, store: StoreDep, settings: SettingsDep, request: Request):
    """All frames of all cameras as one PNG: row = camera (episode order), column = frame."""
    _, ep = await visible_async(store, token, episode_id)
    etag = f'"{ep.content_hash}"'
    headers = {"ETag": etag, "Cache-Control": SHEET_CACHE,
               "X-Frame-Layout": f"rows=cameras;cols=frames;tile={ep.frame_width}x{ep.frame_height}"}
    if request.headers.get("if-none-match") == etag:
        return Response(status_code=304, headers=headers)
    try:
        data = sheet_in_memory(settings.cache_dir, ep.content_hash)  # the usual case: no file, no thread
        if data is None:  # read from the disk cache, or made from the episode file (seconds): in a thread
            data = await anyio.to_thread.run_sync(sheet_bytes, settings.cache_dir, ep.content_hash, ep.path)
    except EpisodeFileError as exc:
        raise HTTPException(410, f"episode {episode_id}: its file cannot be read ({exc.problem})") from exc
    return Response(data, media_type="image/png", headers=headers)
