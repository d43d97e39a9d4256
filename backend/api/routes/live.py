from fastapi import APIRouter, WebSocket, WebSocketDisconnect

from backend import auth
from backend.services.live import CLOSE_UNAUTHORIZED, live_session

router = APIRouter(tags=["live"])


@router.websocket("/live")
async def live(websocket: WebSocket, token: str | None = None):
    """Live trace and run state. Browsers cannot set headers on a WebSocket, so the token comes as `?token=`
    (or an Authorization: Bearer header from other clients): the one place a token may be in a URL, which
    for a WebSocket goes into no browser history and no download link. Revoking the token closes the
    session (4401). Protocol and close codes: backend/services/live.py."""
    header = websocket.headers.get("authorization", "")
    token = token or (header[7:] if header.lower().startswith("bearer ") else None)
    with websocket.app.state.db.sessions() as s:
        who = auth.lookup(s, token)
    if who is None:
        await websocket.close(code=CLOSE_UNAUTHORIZED, reason="a valid token is needed")  # 4000+: application-defined
        return
    await websocket.accept()
    try:
        await live_session(websocket, websocket.app.state.hub, token_id=who.token_id)
    except WebSocketDisconnect:
        pass
