"""The e-stop latch (issue 12): an e-stop holds until an operator resets it, and no run starts meanwhile.

The latch is the audit log read back: the catalog's last `estop` / `estop_reset` action says whether it is
set, so it survives a backend restart (a crash while latched comes back latched: fail safe).
"""

from __future__ import annotations

import threading
from datetime import datetime

from sqlalchemy import select

from backend.db import Database, OperatorAction, now


class EstopLatch:
    def __init__(self, db: Database):
        self.db = db
        self._lock = threading.Lock()
        with db.sessions() as s:
            last = s.scalar(select(OperatorAction).where(OperatorAction.action.in_(("estop", "estop_reset")))
                            .order_by(OperatorAction.id.desc()).limit(1))
        self.state: dict | None = None
        if last is not None and last.action == "estop":
            self.state = {"by": last.user, "at": _iso(last.at), "reason": last.detail.get("reason", "e-stop")}

    @property
    def latched(self) -> bool:
        return self.state is not None

    def view(self) -> dict:
        st = self.state or {}
        return {"latched": self.latched, "by": st.get("by"), "at": st.get("at"), "reason": st.get("reason")}

    def latch(self, user: str, reason: str) -> None:
        with self._lock:
            self.state = {"by": user, "at": _iso(now()), "reason": reason}

    def reset(self, user: str) -> dict | None:
        """Clears the latch; the state it had (None: it was not latched)."""
        with self._lock:
            was, self.state = self.state, None
        with self.db.sessions() as s:
            s.add(OperatorAction(run_id=None, user=user, action="estop_reset", detail={"was": was}))
            s.commit()
        return was

    def conflict_text(self) -> str:
        st = self.state or {}
        return (f"e-stop latched by {st.get('by')} at {st.get('at')} ({st.get('reason')}): reset it first "
                "(POST /api/estop/reset)")


def _iso(t: datetime) -> str:
    return t.isoformat()
