"""Run state changes to await on the event loop: the run manager's threads call `changed()` once a state is in
the catalog; `GET /api/runs/{id}/wait` takes `next_change()` before it reads the run, then awaits it, so a
change filed in between still wakes it, and nothing polls."""

from __future__ import annotations

import asyncio


class StateWatch:
    def __init__(self, loop: asyncio.AbstractEventLoop):
        self.loop = loop
        self._next = asyncio.Event()  # set once, at the next change, then replaced (only ever touched on the loop)

    def changed(self) -> None:
        """From any thread, after the new state is committed."""
        try:
            self.loop.call_soon_threadsafe(self._wake)
        except RuntimeError:  # the loop is closed (shutdown): nobody waits
            pass

    def _wake(self) -> None:
        self._next.set()
        self._next = asyncio.Event()

    def next_change(self) -> asyncio.Event:
        """On the loop: the event the next change sets."""
        return self._next
