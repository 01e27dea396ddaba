"""Annotators, admins and their sign-in tokens. Only SHA-256 hashes of tokens are stored."""

from __future__ import annotations

import hashlib
import secrets

from sqlalchemy import select
from sqlalchemy.orm import Session

from .models import PROCEDURAL_ANNOTATOR, ROLES, Annotator, Study, Token, utcnow

TOKEN_PREFIX = "lorel_"


class UserError(ValueError):
    """Bad input about users (duplicate name, unknown role): shown to the caller as is."""


def hash_token(token: str) -> str:
    # Tokens are 256-bit random strings, so a plain hash is enough (no password stretching needed).
    return hashlib.sha256(token.encode("utf-8", "surrogatepass")).hexdigest()


def new_token() -> str:
    return TOKEN_PREFIX + secrets.token_urlsafe(32)


def issue_token(s: Session, annotator: Annotator, note: str = "", study: Study | None = None) -> str:
    token = new_token()
    s.add(Token(annotator_id=annotator.id, token_hash=hash_token(token), note=note[:200],
                study_id=study.id if study is not None else None))
    s.flush()
    return token


def add_user(s: Session, name: str, role: str = "annotator", *, external_worker_id: str | None = None,
             platform: str | None = None) -> tuple[Annotator, str]:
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
    return a, issue_token(s, a, note="created")


def get_user(s: Session, name: str) -> Annotator | None:
    return s.scalar(select(Annotator).where(Annotator.name == name))


def user_for_token(s: Session, token: str) -> tuple[Annotator, Study | None] | None:
    """The token's user and, for a crowd session, its study; None for an unknown or revoked token."""
    if not token or len(token) > 200:
        return None
    row = s.execute(select(Annotator, Token).join(Token, Token.annotator_id == Annotator.id)
                    .where(Token.token_hash == hash_token(token))).first()
    if row is None:
        return None
    a, t = row
    if t.revoked_at is not None or not a.active:
        return None
    study = s.get(Study, t.study_id) if t.study_id is not None else None
    if study is not None and not study.active:
        return None
    return a, study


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
              completion_code: str | None = None) -> tuple[Study, str]:
    name = name.strip()
    if not name or len(name) > 100:
        raise UserError("a study name must have 1 to 100 characters")
    if s.scalar(select(Study.id).where(Study.name == name)) is not None:
        raise UserError(f"a study named {name!r} already exists")
    key = "study_" + secrets.token_urlsafe(16)
    st = Study(name=name, platform=platform, key_hash=hash_token(key), dataset_id=dataset_id,
               episodes_per_worker=episodes_per_worker,
               completion_code=completion_code or secrets.token_hex(4).upper())
    s.add(st)
    s.flush()
    return st, key


def study_for_key(s: Session, key: str) -> Study | None:
    if not key or len(key) > 200:
        return None
    st = s.scalar(select(Study).where(Study.key_hash == hash_token(key)))
    return st if st is not None and st.active else None


def crowd_annotator(s: Session, study: Study, worker_id: str) -> Annotator:
    """The annotator of one platform worker, made on first visit; the same worker id is the same person."""
    a = s.scalar(select(Annotator).where(Annotator.platform == study.platform,
                                         Annotator.external_worker_id == worker_id))
    if a is None:
        a = Annotator(name=f"{study.platform}:{worker_id}", role="annotator", external_worker_id=worker_id,
                      platform=study.platform, study_id=study.id)
        s.add(a)
        s.flush()
    return a
