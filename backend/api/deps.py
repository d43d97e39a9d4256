"""Dependencies, declared once: the catalog session, the caller and their role, the run manager."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, HTTPException, Path, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy.orm import Session

from backend import auth
from backend.services.runs import RunManager
from backend.settings import Settings

_bearer = HTTPBearer(auto_error=False, description="a token from POST /api/tokens (or DATA/admin-token)")


def db_session(request: Request) -> Iterator[Session]:
    yield from request.app.state.db.session()


def settings(request: Request) -> Settings:
    return request.app.state.settings


def manager(request: Request) -> RunManager:
    return request.app.state.manager


def principal(request: Request, session: Annotated[Session, Depends(db_session)],
              creds: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]) -> auth.Principal:
    # a download link opened by a browser or the rerun viewer cannot send a header: GETs take ?token= too
    token = creds.credentials if creds else (request.query_params.get("token") if request.method == "GET" else None)
    who = auth.lookup(session, token)
    if who is None:
        raise HTTPException(401, "a valid bearer token is needed", headers={"WWW-Authenticate": "Bearer"})
    return who


def _role(role: str):
    def check(who: Annotated[auth.Principal, Depends(principal)]) -> auth.Principal:
        if not who.may(role):
            raise HTTPException(403, f"this needs the {role} role; token '{who.name}' is {who.role}")
        return who
    return check


DB = Annotated[Session, Depends(db_session)]
Manager = Annotated[RunManager, Depends(manager)]
AppSettings = Annotated[Settings, Depends(settings)]
Viewer = Annotated[auth.Principal, Depends(_role("viewer"))]
Operator = Annotated[auth.Principal, Depends(_role("operator"))]
Admin = Annotated[auth.Principal, Depends(_role("admin"))]

# catalog ids: SQL integers (SQLite's are 64-bit signed): a bigger one is a 422, not an overflow in the driver
Id = Annotated[int, Path(ge=1, le=2**62, description="catalog id")]
