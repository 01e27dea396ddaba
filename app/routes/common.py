"""Conversions from rows to API bodies, shared by the route modules."""

from __future__ import annotations

from ..models import Annotation, Annotator, Episode
from ..queue import Progress
from ..schemas import AnnotationOut, EpisodeOut, ProgressOut, UserOut
from ..settings import Settings


def user_out(a: Annotator) -> UserOut:
    return UserOut(id=a.id, name=a.name, role=a.role, platform=a.platform, external_worker_id=a.external_worker_id)


def progress_out(p: Progress) -> ProgressOut:
    return ProgressOut(done=p.done, goal=p.goal, available=p.available, completion_code=p.completion_code)


def episode_out(ep: Episode, settings: Settings) -> EpisodeOut:
    return EpisodeOut(id=ep.id, dataset_id=ep.dataset_id, key=ep.key, cameras=list(ep.cameras),
                      num_frames=ep.num_frames, num_steps=ep.num_steps, frame_width=ep.frame_width,
                      frame_height=ep.frame_height, fps=ep.fps, playback_fps=settings.playback_fps,
                      frames_url=f"/api/episodes/{ep.id}/frames.png",
                      source_resolution=(ep.meta or {}).get("source_resolution") or None,
                      source_url=f"/api/episodes/{ep.id}/source/{{camera}}/{{frame}}"
                      if (ep.meta or {}).get("source_resolution") else None,
                      video_url=f"/api/episodes/{ep.id}/video")


def annotation_out(a: Annotation, duplicate: bool = False) -> AnnotationOut:
    return AnnotationOut(id=a.id, episode_id=a.episode_id, annotator_id=a.annotator_id, instruction=a.text,
                         did_nothing=a.did_nothing, cant_tell=a.cant_tell, source=a.source, created_at=a.created_at,
                         duplicate=duplicate)
