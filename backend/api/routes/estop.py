"""The e-stop: its own path through the backend (issue 12).

The press is an async route that never touches the shared thread pool (a viewer's 48 exports can fill it):
the token check and the call to the worker run on the e-stop's own threads, and the worker is reached on its
own socket (WorkerLink.priority_call), never behind a load. It latches until `POST /api/estop/reset`.
"""

import asyncio
from concurrent.futures import ThreadPoolExecutor

from fastapi import APIRouter, Depends, HTTPException, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from backend import auth
from backend.api.deps import Manager, Operator
from backend.schemas import EstopState, StopOut

router = APIRouter(tags=["e-stop"])
_bearer = HTTPBearer(auto_error=False)
_THREADS = ThreadPoolExecutor(max_workers=2, thread_name_prefix="estop")


def _press(app, token: str | None) -> dict:
    with app.state.manager.estop_db.sessions() as s:  # its own pool: never waits behind other requests
        who = auth.lookup(s, token)
    if who is None:
        raise HTTPException(401, "a valid bearer token is needed", headers={"WWW-Authenticate": "Bearer"})
    return app.state.manager.estop(who.name)


@router.post("/estop", response_model=StopOut, summary="E-stop: torque to zero at once, dynos to rest; latches",
             description="Allowed to every role, in every state: a running run makes its fast stop, one still "
                         "loading or ready is cancelled, and it is always sent to the worker. It latches: no run "
                         "starts (409) until POST /api/estop/reset. `effective`: the worker acknowledged it.")
async def press_estop(request: Request,
                      creds: HTTPAuthorizationCredentials | None = Depends(_bearer)) -> StopOut:  # noqa: B008
    token = creds.credentials if creds else None
    out = await asyncio.get_running_loop().run_in_executor(_THREADS, _press, request.app, token)
    return StopOut(**out)


@router.post("/estop/reset", response_model=EstopState, summary="Reset a latched e-stop (audited)",
             description="Operator role. Refused (409) while a run is still active or when nothing is latched.",
             responses={409: {"description": "not latched, or the bench is not at rest yet"}})
def reset_estop(manager: Manager, who: Operator) -> EstopState:
    return EstopState(**manager.reset_estop(who.name))
