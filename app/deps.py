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


def get_caller(store: StoreDep, cred: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]) -> Caller:
    if cred is None or not cred.credentials:
        raise HTTPException(401, "sign in first: send 'Authorization: Bearer <token>' (open your sign-in link)",
                            headers={"WWW-Authenticate": "Bearer"})
    with store.engine.connect() as conn:  # a bare connection: this runs on every call, a session costs more
        found = user_for_token(conn, cred.credentials)
    if found is None:
        raise HTTPException(401, "unknown, expired or revoked token; ask for a new sign-in link",
                            headers={"WWW-Authenticate": "Bearer"})
    return Caller(*found)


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
