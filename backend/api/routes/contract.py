from functools import cache

from fastapi import APIRouter

from rt_worker.worker.contract import ContractOut, describe

router = APIRouter(tags=["contract"])


@router.get("/contract", response_model=ContractOut,
            summary="The worker/backend contract: run states, settable values and ranges, tick period, channels "
                    "by topic (no token needed: the console reads it before the login)")
def get_contract() -> ContractOut:
    return _contract()


@cache  # fixed for the life of the process
def _contract() -> ContractOut:
    return describe()
