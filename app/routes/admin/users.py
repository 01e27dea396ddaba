"""Admin: users (annotators, admins, planners) and their sign-in links."""

from __future__ import annotations

from fastapi import HTTPException
from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError

from ...deps import AdminDep, SettingsDep, StoreDep
from ...links import sign_in_url
from ...models import Annotation, Annotator
from ...schemas import AdminUserOut, UserIn, UserTokenOut
from ...users import UserError, add_user, issue_token, revoke_tokens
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
            a, token = add_user(s, body.name, body.role)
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
        token = issue_token(s, a, note="admin link")
        out = user_out(a)
    return UserTokenOut(user=out, token=token, sign_in_url=sign_in_url(settings, out.role, token))
