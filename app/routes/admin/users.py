"""Admin: users (annotators, admins, planners) and their sign-in links."""

from __future__ import annotations

from fastapi import HTTPException
from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError

from ...deps import AdminDep, SettingsDep, StoreDep
from ...links import sign_in_url
from ...models import Annotation, Annotator
from ...schemas import AdminUserOut, RevokeOut, UserIn, UserTokenOut
from ...users import UserError, add_user, issue_token, reset_crowd_secret, revoke_tokens
from ..common import user_out
from .base import ERRORS, Id, admin_router

router = admin_router()


@router.get("/users", response_model=list[AdminUserOut], responses=ERRORS)
def list_users(_: AdminDep, store: StoreDep) -> list[AdminUserOut]:
    with store.reading() as s:
        counts = dict(s.execute(select(Annotation.annotator_id, func.count(Annotation.id))
                                .group_by(Annotation.annotator_id)).all())
        return [AdminUserOut(**user_out(a).model_dump(), active=a.active, labels=counts.get(a.id, 0))
                for a in s.scalars(select(Annotator).order_by(Annotator.id))]


@router.post("/users", response_model=UserTokenOut, status_code=201, responses=ERRORS)
def create_user(body: UserIn, _: AdminDep, store: StoreDep, settings: SettingsDep) -> UserTokenOut:
    try:
        with store.writing() as s:
            a, token = add_user(s, body.name, body.role, lifetime=settings.user_token_lifetime)
            out = user_out(a)
    except (UserError, IntegrityError) as exc:
        raise HTTPException(409, str(exc) if isinstance(exc, UserError) else "that name is taken") from exc
    return UserTokenOut(user=out, token=token, sign_in_url=sign_in_url(settings, out.role, token))


@router.post("/users/{user_id}/token", response_model=UserTokenOut, responses=ERRORS)
def new_sign_in_link(user_id: Id, _: AdminDep, store: StoreDep, settings: SettingsDep,
                     revoke_old: bool = False) -> UserTokenOut:
    """A fresh sign-in link for a user (tokens are stored hashed, so an old link cannot be shown again)."""
    with store.writing() as s:
        a = s.get(Annotator, user_id)
        if a is None or a.name == "procedural":
            raise HTTPException(404, f"no user {user_id} who can sign in")
        if revoke_old:
            revoke_tokens(s, a)
        token = issue_token(s, a, note="admin link", lifetime=settings.user_token_lifetime)
        out = user_out(a)
    return UserTokenOut(user=out, token=token, sign_in_url=sign_in_url(settings, out.role, token))


def _signable(s, user_id: int) -> Annotator:
    a = s.get(Annotator, user_id)
    if a is None or a.name == "procedural":
        raise HTTPException(404, f"no user {user_id} who can sign in")
    return a


@router.post("/users/{user_id}/revoke", response_model=RevokeOut, responses=ERRORS)
def revoke(user_id: Id, caller: AdminDep, store: StoreDep) -> RevokeOut:
    """End every token of a user at once (their sign-in links and crowd sessions stop working)."""
    if user_id == caller.user.id:
        raise HTTPException(409, "you would lock yourself out; ask another admin, or use `lorel users revoke`")
    with store.writing() as s:
        return RevokeOut(revoked_tokens=revoke_tokens(s, _signable(s, user_id)))


@router.post("/users/{user_id}/crowd-reset", response_model=RevokeOut, responses=ERRORS)
def crowd_reset(user_id: Id, _: AdminDep, store: StoreDep) -> RevokeOut:
    """A crowd worker who lost the browser they started in: the next visit of their worker id starts afresh."""
    with store.writing() as s:
        a = _signable(s, user_id)
        if a.platform is None:
            raise HTTPException(409, f"user {user_id} is not a crowd worker")
        return RevokeOut(revoked_tokens=reset_crowd_secret(s, a))
