"""Annotators, admins and their sign-in tokens. Only SHA-256 hashes of tokens are stored."""

from __future__ import annotations

import datetime as dt
import hashlib
import hmac
import secrets

from sqlalchemy import bindparam, func, select
from sqlalchemy.engine import Connection
from sqlalchemy.orm import Session

from .models import PROCEDURAL_ANNOTATOR, ROLES, Annotator, Study, Token, utcnow

TOKEN_PREFIX = "lorel_"
# A crowd session's token says so: the annotators' hot routes run a crowd session in their transaction and skip
# PostgreSQL's one-call functions (app.queue), which would only answer that it needs the transaction. ("." never
# occurs in token_urlsafe's output, so no other token starts with it.) The token's user and study still come from
# the store; the prefix decides nothing about access.
CROWD_TOKEN_PREFIX = TOKEN_PREFIX + "crowd."
SECRET_PREFIX = "crowd_"
# The defaults of app.settings (user_token_days, crowd_token_hours), for callers without settings.
USER_TOKEN_LIFETIME = dt.timedelta(days=30)
CROWD_TOKEN_LIFETIME = dt.timedelta(hours=24)


class UserError(ValueError):
    """Bad input about users (duplicate name, unknown role): shown to the caller as is."""


class CrowdRefused(Exception):
    """A study link visit that may not sign in: status code and a message for the worker."""

    def __init__(self, status_code: int, message: str):
        super().__init__(message)
        self.status_code, self.message = status_code, message


def hash_token(token: str) -> str:
    # Tokens are 256-bit random strings, so a plain hash is enough (no password stretching needed).
    return hashlib.sha256(token.encode("utf-8", "surrogatepass")).hexdigest()


def new_token(crowd: bool = False) -> str:
    return (CROWD_TOKEN_PREFIX if crowd else TOKEN_PREFIX) + secrets.token_urlsafe(32)


def is_crowd_token(token: str) -> bool:
    return token.startswith(CROWD_TOKEN_PREFIX)


def issue_token(s: Session, annotator: Annotator, note: str = "", study: Study | None = None,
                lifetime: dt.timedelta | None = None) -> str:
    """A new token; it ends after `lifetime` (default: a crowd session's for a study, a user link's otherwise)."""
    token = new_token(crowd=study is not None)
    if lifetime is None:
        lifetime = CROWD_TOKEN_LIFETIME if study is not None else USER_TOKEN_LIFETIME
    now = utcnow()
    s.add(Token(annotator_id=annotator.id, token_hash=hash_token(token), note=note[:200],
                study_id=study.id if study is not None else None, created_at=now, expires_at=now + lifetime))
    s.flush()
    return token


def add_user(s: Session, name: str, role: str = "annotator", *, external_worker_id: str | None = None,
             platform: str | None = None, lifetime: dt.timedelta | None = None) -> tuple[Annotator, str]:
    name = name.strip()
    if not name or len(name) > 200:
        raise UserError("a user name must have 1 to 200 characters")
    if ":" in name:
        raise UserError("user names may not contain ':' (reserved for crowd workers, platform:worker_id)")
    if name == PROCEDURAL_ANNOTATOR:
        raise UserError(f"'{PROCEDURAL_ANNOTATOR}' is reserved for procedural labels")
    if role not in ROLES:
        raise UserError(f"unknown role {role!r} ({', '.join(ROLES)})")
    if s.scalar(select(Annotator.id).where(Annotator.name == name)) is not None:
        raise UserError(f"a user named {name!r} already exists")
    a = Annotator(name=name, role=role, external_worker_id=external_worker_id, platform=platform)
    s.add(a)
    s.flush()
    return a, issue_token(s, a, note="created", lifetime=lifetime)


def get_user(s: Session, name: str) -> Annotator | None:
    return s.scalar(select(Annotator).where(Annotator.name == name))


_A, _T, _S = Annotator.__table__.c, Token.__table__.c, Study.__table__.c
# The token's row, its user and its study, in plain Core: this runs on every API call, and ORM loading of three
# objects cost several times the query (benchmarks/load_service.py --capacity). Routes on the annotators' hot path
# extend these columns with their own (app.deps.authenticate, app.routes.episodes) so that signing in costs no
# round trip of its own.
TOKEN_COLUMNS = (_A.id, _A.name, _A.role, _A.platform, _A.external_worker_id, _A.active, _T.revoked_at, _T.expires_at,
                 _S.id, _S.name, _S.platform, _S.dataset_id, _S.episodes_per_worker, _S.completion_code, _S.active)
TOKEN_JOIN = (Token.__table__.join(Annotator.__table__, _A.id == _T.annotator_id)
              .outerjoin(Study.__table__, _S.id == _T.study_id))
TOKEN_HASH = bindparam("h")
_TOKEN_LOOKUP = select(*TOKEN_COLUMNS).select_from(TOKEN_JOIN).where(_T.token_hash == TOKEN_HASH)
# The same, locking the user's row (PostgreSQL FOR UPDATE; SQLite's write transaction already excludes others):
# the queue serialises each annotator's operations on that row, so a write route signs in and takes its first lock
# in one statement.
_TOKEN_LOOKUP_LOCKED = _TOKEN_LOOKUP.with_for_update(of=Annotator.__table__)


def token_ok(token: str) -> bool:
    return bool(token) and len(token) <= 200


def caller_from_row(row, now: dt.datetime | None = None) -> tuple[Annotator, Study | None] | None:
    """The user and study of a row that starts with TOKEN_COLUMNS; None if the token is revoked or expired, or its
    user or study is inactive. Both come back detached (in no session): callers read fields and pass ids on."""
    (aid, name, role, platform, ext, active, revoked, expires, sid, sname, splatform, sds, sper, scode,
     sactive) = row[:len(TOKEN_COLUMNS)]
    if revoked is not None or not active:
        return None
    if expires is not None and expires <= (now or utcnow()):
        return None
    if sid is not None and not sactive:
        return None
    a = Annotator(id=aid, name=name, role=role, platform=platform, external_worker_id=ext, active=active)
    study = None if sid is None else Study(id=sid, name=sname, platform=splatform, dataset_id=sds,
                                           episodes_per_worker=sper, completion_code=scode, active=sactive)
    return a, study


def user_for_token(s: Session | Connection, token: str, now: dt.datetime | None = None, *,
                   lock: bool = False) -> tuple[Annotator, Study | None] | None:
    """The token's user and, for a crowd session, its study; None for an unknown, expired or revoked token.
    ``lock`` also locks the user's row for the rest of the transaction (see _TOKEN_LOOKUP_LOCKED)."""
    if not token_ok(token):
        return None
    row = s.execute(_TOKEN_LOOKUP_LOCKED if lock else _TOKEN_LOOKUP, {"h": hash_token(token)}).first()
    return None if row is None else caller_from_row(row, now)


def procedural_annotator(s: Session) -> Annotator:
    """The system annotator whose annotations are simulator labels; it has no tokens, so nobody signs in as it."""
    a = get_user(s, PROCEDURAL_ANNOTATOR)
    if a is None:
        a = Annotator(name=PROCEDURAL_ANNOTATOR, role="annotator")
        s.add(a)
        s.flush()
    return a


def revoke_tokens(s: Session, annotator: Annotator) -> int:
    n = 0
    for t in s.scalars(select(Token).where(Token.annotator_id == annotator.id, Token.revoked_at.is_(None))):
        t.revoked_at = utcnow()
        n += 1
    return n


def add_study(s: Session, name: str, platform: str, *, dataset_id: int | None, episodes_per_worker: int,
              completion_code: str | None = None, max_participants: int = 100) -> tuple[Study, str]:
    name = name.strip()
    if not name or len(name) > 100:
        raise UserError("a study name must have 1 to 100 characters")
    if s.scalar(select(Study.id).where(Study.name == name)) is not None:
        raise UserError(f"a study named {name!r} already exists")
    key = "study_" + secrets.token_urlsafe(16)
    st = Study(name=name, platform=platform, key_hash=hash_token(key), dataset_id=dataset_id,
               episodes_per_worker=episodes_per_worker, max_participants=max_participants,
               completion_code=completion_code or secrets.token_hex(4).upper())
    s.add(st)
    s.flush()
    return st, key


def study_for_key(s: Session, key: str) -> Study | None:
    if not key or len(key) > 200:
        return None
    st = s.scalar(select(Study).where(Study.key_hash == hash_token(key)))
    return st if st is not None and st.active else None


def _secret_ok(given: str | None, stored: str) -> bool:
    return bool(given) and len(given) <= 200 and hmac.compare_digest(hash_token(given), stored)


def study_participants(s: Session, study: Study) -> int:
    """Workers who have signed in to the study (one crowd session token each at least)."""
    return s.scalar(select(func.count(func.distinct(Token.annotator_id))).where(Token.study_id == study.id)) or 0


def crowd_annotator(s: Session, study: Study, worker_id: str, secret: str | None) -> tuple[Annotator, str | None]:
    """The annotator of one platform worker and, at the first visit, the secret that binds later sessions to it.

    A worker id alone signs in only once: the browser of that first visit keeps the secret, and every later
    session of that id must show it (an admin's reset clears it). New ids beyond the study's participant cap
    are refused. The study row is locked first so that two first visits cannot both take the last place.
    """
    s.execute(select(Study.id).where(Study.id == study.id).with_for_update())
    a = s.scalar(select(Annotator).where(Annotator.platform == study.platform,
                                         Annotator.external_worker_id == worker_id))
    joined = a is not None and s.scalar(select(Token.id).where(Token.study_id == study.id,
                                                               Token.annotator_id == a.id).limit(1)) is not None
    if not joined and study_participants(s, study) >= study.max_participants:
        raise CrowdRefused(403, "this study has all the participants it needs; thank you for your interest")
    if a is not None and a.crowd_secret_hash is not None:
        if not _secret_ok(secret, a.crowd_secret_hash):
            raise CrowdRefused(401, "this worker ID has already started in another browser; continue there "
                                    "(or ask the researcher to reset your session)")
        return a, None
    if a is None:
        a = Annotator(name=f"{study.platform}:{worker_id}", role="annotator", external_worker_id=worker_id,
                      platform=study.platform, study_id=study.id)
        s.add(a)
    new_secret = SECRET_PREFIX + secrets.token_urlsafe(32)
    a.crowd_secret_hash = hash_token(new_secret)
    s.flush()
    return a, new_secret


def reset_crowd_secret(s: Session, annotator: Annotator) -> int:
    """Forget a crowd worker's browser binding and end its sessions: the next visit of the id starts afresh."""
    annotator.crowd_secret_hash = None
    return revoke_tokens(s, annotator)
