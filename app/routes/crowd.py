"""Crowd platforms: a study link signs platform workers in by their external worker id.

What a link alone can do is bounded (docs/service.md): a cap on participants per study, a rate limit on
sessions per client address, a short first lease for an identity that has not submitted (app.routes.tasks),
and a secret issued at a worker id's first visit that every later session of that id must show.
"""

from __future__ import annotations

import math
import threading
import time

from fastapi import APIRouter, HTTPException, Request
from sqlalchemy.exc import IntegrityError

from ..deps import SettingsDep, StoreDep
from ..schemas import CrowdSessionIn, CrowdSessionOut, Message
from ..users import CrowdRefused, crowd_annotator, issue_token, study_for_key
from .common import user_out

router = APIRouter(prefix="/api/crowd", tags=["annotate"])


class RateLimiter:
    """Token buckets per key (client address): `rate` a second, up to `burst` at once. In memory, per process.

    At most `max_keys` addresses are remembered; when full, buckets that have refilled are dropped first
    (they carry no state), so a flood of addresses cannot grow memory without bound.
    """

    def __init__(self, rate: float, burst: int, max_keys: int = 50_000):
        self.rate, self.burst, self.max_keys = rate, burst, max_keys
        self._buckets: dict[str, tuple[float, float]] = {}
        self._lock = threading.Lock()

    def take(self, key: str, now: float | None = None) -> float:
        """0 if allowed (one unit taken), else the seconds to wait."""
        now = time.monotonic() if now is None else now
        with self._lock:
            level, last = self._buckets.get(key, (float(self.burst), now))
            level = min(float(self.burst), level + (now - last) * self.rate)
            if level < 1:
                self._buckets[key] = (level, now)
                return (1 - level) / self.rate
            if key not in self._buckets and len(self._buckets) >= self.max_keys:
                self._prune(now)
            self._buckets[key] = (level - 1, now)
            return 0.0

    def _prune(self, now: float) -> None:
        full = [k for k, (lv, t) in self._buckets.items() if lv + (now - t) * self.rate >= self.burst]
        for k in full or list(self._buckets)[: self.max_keys // 10]:
            del self._buckets[k]


def _limiter(request: Request, settings) -> RateLimiter:
    lim = getattr(request.app.state, "crowd_limiter", None)
    if lim is None:
        lim = request.app.state.crowd_limiter = RateLimiter(settings.crowd_sessions_per_minute / 60,
                                                            settings.crowd_sessions_burst)
    return lim


@router.post("/session", response_model=CrowdSessionOut,
             responses={401: {"model": Message}, 403: {"model": Message}, 429: {"model": Message}})
def crowd_session(body: CrowdSessionIn, store: StoreDep, settings: SettingsDep, request: Request) -> CrowdSessionOut:
    """Exchange a study key and a worker id (as MTurk / Prolific pass them) for an annotator token.

    The first visit of a worker id also returns `secret`; the browser keeps it and sends it with every later
    session of that id, which is refused without it (401)."""
    wait = _limiter(request, settings).take(request.client.host if request.client else "?")
    if wait:
        raise HTTPException(429, "too many sign-ins from your network; wait a minute and reload the page",
                            headers={"Retry-After": str(math.ceil(wait))})
    for attempt in range(2):  # two first visits of one worker at once: the loser retries and finds the winner's row
        try:
            with store.writing() as s:
                study = study_for_key(s, body.study)
                if study is None:
                    raise HTTPException(401, "unknown or closed study link")
                try:
                    a, secret = crowd_annotator(s, study, body.worker_id, body.secret)
                except CrowdRefused as exc:
                    raise HTTPException(exc.status_code, exc.message) from exc
                token = issue_token(s, a, note=f"crowd {body.assignment_id or ''}", study=study,
                                    lifetime=settings.crowd_token_lifetime)
                return CrowdSessionOut(token=token, secret=secret, user=user_out(a), study=study.name,
                                       platform=study.platform, goal=study.episodes_per_worker)
        except IntegrityError:
            if attempt:
                raise
    raise AssertionError("unreachable")
