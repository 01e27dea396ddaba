"""An episode's recorded (source-resolution) images one by one, and the episode as a WebM video.

The annotator page plays source images frame by frame on canvases (frame-exact stepping, all cameras on one
clock); the video is for people and tools that want a file (lorel/data/video.py says why WebM/VP9). Both are
addressed by the episode file's content hash, so they are cached for good.
"""

from __future__ import annotations

import hashlib
from typing import Annotated, Literal

from fastapi import APIRouter, HTTPException, Path, Query, Request
from fastapi.responses import FileResponse, Response

from lorel.data.episode import EpisodeFileError, EpisodeReader
from lorel.data.video import episode_video

from ..deps import SettingsDep, StoreDep, TokenDep
from ..schemas import Message
from .episodes import ERRORS, EpisodeId, visible

router = APIRouter(prefix="/api/episodes", tags=["episodes"])
CACHE = "private, max-age=86400, immutable"
MEDIA = {"jpeg": "image/jpeg", "png": "image/png"}


@router.get("/{episode_id}/source/{camera}/{frame}", response_class=Response,
            responses={200: {"content": {"image/jpeg": {}, "image/png": {}}, "description": "one recorded image"},
                       304: {"description": "not modified"}, 410: {"model": Message}, **ERRORS})
def source_frame(episode_id: EpisodeId, camera: Annotated[str, Path(max_length=40)],
                 frame: Annotated[int, Path(ge=0, le=100_000)], token: TokenDep, store: StoreDep, request: Request):
    """Frame ``frame`` of ``camera`` as it was recorded (robot logs keep it; see EpisodeOut.source_resolution)."""
    _, ep = visible(store, token, episode_id)
    if camera not in (ep.meta or {}).get("source_resolution", {}):
        raise HTTPException(404, f"episode {episode_id} kept no source images for camera {camera!r}")
    if frame >= ep.num_frames:
        raise HTTPException(404, f"episode {episode_id} has frames 0..{ep.num_frames - 1}, not {frame}")
    etag = f'"{ep.content_hash}-{camera}-{frame}"'
    if request.headers.get("if-none-match") == etag:
        return Response(status_code=304, headers={"ETag": etag, "Cache-Control": CACHE})
    try:
        with EpisodeReader(ep.path) as r:
            fmt, data = r.source_frame(camera, frame)
    except EpisodeFileError as exc:
        raise HTTPException(410, f"episode {episode_id}: its file cannot be read ({exc.problem})") from exc
    return Response(data, media_type=MEDIA.get(fmt, "application/octet-stream"),
                    headers={"ETag": etag, "Cache-Control": CACHE})


@router.get("/{episode_id}/video", response_class=FileResponse,
            responses={200: {"content": {"video/webm": {}}, "description": "VP9 WebM, cameras tiled"},
                       410: {"model": Message}, **ERRORS})
def video(episode_id: EpisodeId, token: TokenDep, store: StoreDep, settings: SettingsDep,
          camera: Annotated[list[str] | None, Query(max_length=16, description="cameras (default: all)")] = None,
          resolution: Annotated[Literal["source", "model"], Query(description="source where the episode kept "
                                                                               "it, else model")] = "source",
          fps: Annotated[float | None, Query(gt=0, le=120, description="default: the player's 1x rate")] = None):
    _, ep = visible(store, token, episode_id)
    cams = camera or list(ep.cameras)
    unknown = [c for c in cams if c not in ep.cameras]
    if unknown:
        raise HTTPException(422, f"camera: episode {episode_id} has cameras {list(ep.cameras)}, not {unknown[0]!r}")
    rate = fps or settings.playback_fps
    variant = hashlib.sha256(f"{cams}|{resolution}|{rate}".encode()).hexdigest()[:16]
    out = settings.cache_dir / "videos" / ep.content_hash[:2] / f"{ep.content_hash}-{variant}.webm"
    if not out.is_file():
        try:
            episode_video(ep.path, out, rate, cams, source=resolution == "source")
        except EpisodeFileError as exc:
            raise HTTPException(410, f"episode {episode_id}: its file cannot be read ({exc.problem})") from exc
    return FileResponse(out, media_type="video/webm", filename=f"{ep.key.replace('/', '_')}.webm",
                        headers={"Cache-Control": CACHE}, content_disposition_type="inline")
