from fastapi import APIRouter, HTTPException

from backend.api.deps import Viewer
from backend.schemas import ParameterSetOut, ParameterSetSummary
from rt_worker import paramset

router = APIRouter(prefix="/parameter-sets", tags=["parameter sets"])


def _load(name: str) -> paramset.ParameterSet:
    if name not in paramset.list_sets():  # a name, never a path
        raise HTTPException(404, f"no parameter set '{name}' (known: {', '.join(paramset.list_sets())})")
    return paramset.load(name)


@router.get("", response_model=list[ParameterSetSummary], summary="Parameter sets in maps/params, with their overlays")
def list_parameter_sets(_: Viewer) -> list[ParameterSetSummary]:
    out = []
    for name in paramset.list_sets():
        ps = _load(name)
        out.append(ParameterSetSummary(name=name, sha256=ps.sha256, components=sorted(ps.values),
                                       overlaid=list(ps.overlaid)))
    return out


@router.get("/{name}", response_model=ParameterSetOut, summary="Every value of a set, by component (SI units "
            "or the unit in the key)")
def get_parameter_set(name: str, _: Viewer) -> ParameterSetOut:
    ps = _load(name)
    return ParameterSetOut(name=name, sha256=ps.sha256, components=sorted(ps.values), overlaid=list(ps.overlaid),
                           values=ps.values)
