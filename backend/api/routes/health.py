from fastapi import APIRouter, Request

from backend.schemas import Health
from backend.services.runs import software_version

router = APIRouter(tags=["health"])


@router.get("/health", response_model=Health, summary="Liveness of the backend and its worker (no token needed)")
def get_health(request: Request) -> Health:
    m = request.app.state.manager
    link = m.link
    active = m.active
    ok = link.connected and not m.faults
    return Health(status="ok" if ok else "degraded", version=software_version(),
                  worker={"connected": link.connected, "pid": link.pid, "spawned": link.spawn,
                          "lost_reason": link.lost_reason, "restarts": link.restarts},
                  active_run=active.id if active else None, estop_latched=m.latch.latched, estop=m.latch.view(),
                  faults=list(m.faults), live=request.app.state.hub.stats)
