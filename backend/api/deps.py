"""Dependencies, declared once: the catalog session, the caller and their role, the run manager."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, HTTPException, Path, Query, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy.orm import Session

from backend import auth
from backend.services import exports
from backend.services.runs import RunManager
from backend.settings import Settings

_bearer = HTTPBearer(auto_error=False, description="a token from POST /api/tokens (or DATA/admin-token)")


def db_session(request: Request) -> Iterator[Session]:
    yield from request.app.state.db.session()


def settings(request: Request) -> Settings:
    return request.app.state.settings


def manager(request: Request) -> RunManager:
    return request.app.state.manager


def _unauthorized(what: str = "a valid bearer token is needed") -> HTTPException:
    return HTTPException(401, what, headers={"WWW-Authenticate": "Bearer"})


def principal(session: Annotated[Session, Depends(db_session)],
              creds: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]) -> auth.Principal:
    # the header only: a token in a URL ends up in browser and shell history (links carry tickets instead)
    who = auth.lookup(session, creds.credentials if creds else None)
    if who is None:
        raise _unauthorized()
    return who


def _role(role: str):
    def check(who: Annotated[auth.Principal, Depends(principal)]) -> auth.Principal:
        if not who.may(role):
            raise HTTPException(403, f"this needs the {role} role; token '{who.name}' is {who.role}")
        return who
    return check


def ticket_key(request: Request) -> bytes:
    return auth.ticket_key(request.app.state.settings.data_dir)


def csv_query(rate_hz: Annotated[float, Query(gt=0, le=4000, description="CSV rows per second [Hz], dividing "
                                                                         "4000", allow_inf_nan=False)] = 100.0,
              channels: Annotated[str | None, Query(max_length=10_000, description="CSV: comma-separated channel "
                                                                                  "names (default: all)")] = None,
              ) -> tuple[int, tuple[str, ...] | None]:
    """A CSV request in its canonical form (exports.csv_request): what its file and its ticket are named by."""
    return exports.csv_request(rate_hz, channels)


def ticket_query(kind: str, csv: tuple[int, tuple[str, ...] | None]) -> str:
    """The query a ticket is good for: a CSV's canonical rate and channels, nothing for a whole file."""
    if kind != "csv":
        return ""
    rate, channels = csv
    return f"rate_hz={rate}" + ("" if channels is None else f"&channels={','.join(channels)}")


CsvQuery = Annotated[tuple[int, tuple[str, ...] | None], Depends(csv_query)]


def downloader(run_id: str, kind: str, csv: CsvQuery, session: Annotated[Session, Depends(db_session)],
               creds: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
               key: Annotated[bytes, Depends(ticket_key)],
               ticket: Annotated[str | None, Query(max_length=2000, description="from POST /api/runs/{id}/tickets, "
                                                                               "for a link without a header")] = None,
               ) -> auth.Principal:
    """Who downloads: the bearer token, or a ticket made for exactly this run, file and query."""
    if creds is not None or ticket is None:
        return principal(session, creds)
    t = auth.read_ticket(key, ticket)
    if t is None:
        raise _unauthorized("the ticket is not valid (expired? get a new one: POST /api/runs/{id}/tickets)")
    if (t.run_id, t.kind, t.query) != (run_id, kind, ticket_query(kind, csv)):
        raise _unauthorized(f"the ticket is for another file ({t.kind} of run {t.run_id}"
                            f"{', ' + t.query if t.query else ''})")
    who = auth.lookup_id(session, t.token_id)
    if who is None:
        raise _unauthorized("the ticket's token was revoked")
    return who


DB = Annotated[Session, Depends(db_session)]
Manager = Annotated[RunManager, Depends(manager)]
AppSettings = Annotated[Settings, Depends(settings)]
Viewer = Annotated[auth.Principal, Depends(_role("viewer"))]
Operator = Annotated[auth.Principal, Depends(_role("operator"))]
Admin = Annotated[auth.Principal, Depends(_role("admin"))]
Downloader = Annotated[auth.Principal, Depends(downloader)]
TicketKey = Annotated[bytes, Depends(ticket_key)]

# catalog ids: SQL integers (SQLite's are 64-bit signed): a bigger one is a 422, not an overflow in the driver
Id = Annotated[int, Path(ge=1, le=2**62, description="catalog id")]
