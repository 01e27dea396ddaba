"""Typed dependencies shared by the routes: the store, the settings, and who is calling."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, HTTPException, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from .db import Store
from .models import Annotator, Study
from .settings import Settings
from .users import user_for_token

bearer = HTTPBearer(auto_error=False, description="a per-annotator token (from a sign-in link or a crowd session)")


# async: FastAPI runs a plain `def` dependency in its thread pool, a hand-off per call for what is an attribute read.
async def get_store(request: Request) -> Store:
    return request.app.state.store


async def get_settings_dep(request: Request) -> Settings:
    return request.app.state.settings


StoreDep = Annotated[Store, Depends(get_store)]
SettingsDep = Annotated[Settings, Depends(get_settings_dep)]


@dataclass
class Caller:
    user: Annotator
    study: Study | None

    @property
    def is_admin(self) -> bool:
        return self.user.role == "admin"


SIGN_IN_FIRST = "sign in first: send 'Authorization: Bearer <token>' (open your sign-in link)"
BAD_TOKEN = "unknown, expired or revoked token; ask for a new sign-in link"


def unauthorized(message: str = BAD_TOKEN) -> HTTPException:
    return HTTPException(401, message, headers={"WWW-Authenticate": "Bearer"})


async def get_token(cred: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]) -> str:
    """The bearer token as sent, not yet checked: the annotators' hot routes check it inside their own transaction
    (authenticate), which saves a connection and a round trip per call."""
    if cred is None or not cred.credentials:
        raise unauthorized(SIGN_IN_FIRST)
    return cred.credentials


TokenDep = Annotated[str, Depends(get_token)]


def authenticate(s, token: str, *, lock: bool = False) -> Caller:
    """The caller of `token`, looked up in the session or connection `s`; 401 if it does not sign in. ``lock``
    locks the user's row too (the queue's first lock: app.queue)."""
    found = user_for_token(s, token, lock=lock)
    if found is None:
        raise unauthorized()
    return Caller(*found)


def get_caller(store: StoreDep, token: TokenDep) -> Caller:
    with store.quick_read() as conn:  # a bare connection: this runs on every call, a session costs more
        return authenticate(conn, token)


async def get_admin(caller: Annotated[Caller, Depends(get_caller)]) -> Caller:
    if not caller.is_admin:
        raise HTTPException(403, "this needs an admin; annotators cannot use admin routes")
    return caller


async def get_planner(caller: Annotated[Caller, Depends(get_caller)]) -> Caller:
    if caller.user.role not in ("planner", "admin"):
        raise HTTPException(403, "planning needs a planner token (`lorel users add NAME --role planner`) or an admin")
    return caller


CallerDep = Annotated[Caller, Depends(get_caller)]
AdminDep = Annotated[Caller, Depends(get_admin)]
PlannerDep = Annotated[Caller, Depends(get_planner)]
