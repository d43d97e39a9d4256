from fastapi import APIRouter

from backend.api.deps import Viewer
from backend.schemas import SignalOut
from rt_worker.signals import SIGNALS

router = APIRouter(prefix="/signals", tags=["signals"])


@router.get("", response_model=list[SignalOut], summary="Every traced channel, from the one signal schema")
def list_signals(_: Viewer) -> list[SignalOut]:
    return [SignalOut(**s._asdict()) for s in SIGNALS]
