"""Extracted features into ``features.h5`` off the driver's main thread.

The HDF5 library's own cost of one image group (six datasets, three attributes: ~0.6 ms of CPU on a quiet
core, measured) is inherent to the one-group-per-image layout, and on the driver it is serial work that
every worker waits behind. :class:`FeatureWriter` takes it off the main thread: results are queued and a
writer thread stores them in batches (:meth:`FeatureStore.put_many`, one flush per batch), so the main
thread only deserialises results and submits tasks. :meth:`close` writes everything queued (also when the
build was interrupted by an exception) and re-raises a write error; a SIGKILL loses at most the batches not
yet written.
"""
from __future__ import annotations

import logging
import queue
import threading
import time

from .types import Features

log = logging.getLogger(__name__)

_STOP = object()


class FeatureWriter:
    """Queue ``(name, features)`` with :meth:`put`; a thread writes them to ``store`` in batches of ``batch``
    images, or fewer once ``interval_s`` has passed since the last write. ``threaded=False`` writes in the
    calling thread (same batches)."""

    def __init__(self, store, batch: int = 16, interval_s: float = 2.0, threaded: bool = True) -> None:
        self.store, self.batch, self.interval_s = store, max(int(batch), 1), float(interval_s)
        self.written = 0
        self._pending: list[tuple[str, Features]] = []
        self._last = time.monotonic()
        self._error: BaseException | None = None
        self._queue: queue.Queue | None = queue.Queue() if threaded else None
        self._thread = threading.Thread(target=self._run, name="features.h5 writer", daemon=True) if threaded else None
        if self._thread is not None:
            self._thread.start()

    # ------------------------------------------------------------------ caller side
    def put(self, name: str, features: Features) -> None:
        self._raise()
        if self._queue is None:
            self._add(name, features)
        else:
            self._queue.put((name, features))

    def close(self) -> None:
        """Write what is queued, stop the thread, re-raise a write error."""
        if self._thread is not None:
            self._queue.put(_STOP)
            self._thread.join()
            self._thread = None
        else:
            self._write()
        self._raise()

    def __enter__(self) -> "FeatureWriter":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _raise(self) -> None:
        if self._error is not None:
            err, self._error = self._error, None
            raise err

    # ------------------------------------------------------------------ writer side
    def _add(self, name: str, features: Features) -> None:
        self._pending.append((name, features))
        if len(self._pending) >= self.batch or time.monotonic() - self._last >= self.interval_s:
            self._write()

    def _write(self) -> None:
        if self._pending:
            self.store.put_many(self._pending)
            self.written += len(self._pending)
            self._pending.clear()
        self._last = time.monotonic()

    def _run(self) -> None:
        while True:
            try:
                item = self._queue.get(timeout=max(self.interval_s, 0.05))
            except queue.Empty:
                item = None
            if self._error is not None:  # a write failed: drop the rest (the caller re-raises the error)
                if item is _STOP:
                    return
                continue
            try:
                if item is _STOP:
                    self._write()
                    return
                if item is None:
                    if time.monotonic() - self._last >= self.interval_s:
                        self._write()
                else:
                    self._add(*item)
            except BaseException as err:  # reported to the caller by put/close
                log.debug("features.h5 writer failed: %s", err)
                self._error = err
                self._pending.clear()
