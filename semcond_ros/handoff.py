"""One-slot hand-off between the node's two worker stages (issue #12, node parameter ``overlap``).

With ``overlap`` on, the worker thread only extracts features and the localization thread matches, solves
PnP and publishes, so the extraction of frame t+1 runs while frame t is matched. The extraction stage puts
its result here and waits while the slot is full (back-pressure: newer frames keep replacing older ones
in the node's input queue, so the frame extracted next is always the latest); the localization stage takes
it. No ROS here — plain threading, so it is testable on its own.
"""
from __future__ import annotations

import threading
from typing import Any


class Handoff:
    """A blocking one-item slot; ``close()`` wakes every waiter (``put`` then returns False, ``get`` None)."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item: Any = None
        self._full = False
        self._closed = False

    def put(self, item: Any, poll_s: float = 0.2) -> bool:
        """Wait until the slot is free, then fill it; False when closed meanwhile."""
        with self._cond:
            while self._full and not self._closed:
                self._cond.wait(timeout=poll_s)
            if self._closed:
                return False
            self._item, self._full = item, True
            self._cond.notify_all()
            return True

    def get(self, poll_s: float = 0.2) -> Any:
        """Wait for an item and take it; None once closed (and empty)."""
        with self._cond:
            while not self._full and not self._closed:
                self._cond.wait(timeout=poll_s)
            if not self._full:
                return None
            item, self._item, self._full = self._item, None, False
            self._cond.notify_all()
            return item

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    @property
    def closed(self) -> bool:
        return self._closed
