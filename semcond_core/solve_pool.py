"""A few threads for the verifier's independent solves (pycolmap releases the GIL while it estimates).

:class:`SolvePool` runs callables on ``threads`` worker threads and hands back :class:`Pending` results,
read in the order the caller chooses, so the outcome is the same as calling them one after another;
with ``threads <= 1`` nothing runs until :meth:`Pending.result` is called, in the caller's thread.
The localizer submits a query's group PnPs before its merged PnP, so they run on the second core while
the merged pose is being solved (:meth:`semcond_core.verification.Verifier.prepare`).
"""
from __future__ import annotations

import threading
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, Callable


class Pending:
    """A result that is computed by a pool thread (``future``) or, lazily, by the first :meth:`result` call."""

    def __init__(self, future: Future | None = None, call: Callable[[], Any] | None = None) -> None:
        self._future, self._call = future, call
        self._done, self._value = False, None

    def done(self) -> bool:
        """Whether :meth:`result` would return without waiting (a lazy call: once it has been made)."""
        return self._future.done() if self._future is not None else self._done

    def result(self) -> Any:
        if self._future is not None:
            return self._future.result()
        if not self._done:
            self._value, self._done, self._call = self._call(), True, None
        return self._value


class SolvePool:
    """``threads`` worker threads, started on first use (``threads <= 1``: none, everything lazy and inline)."""

    def __init__(self, threads: int = 2) -> None:
        self.threads = int(threads)
        self._pool: ThreadPoolExecutor | None = None
        self._lock = threading.Lock()

    def submit(self, fn: Callable[..., Any], *args: Any) -> Pending:
        if self.threads <= 1:
            return Pending(call=lambda: fn(*args))
        with self._lock:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(self.threads, thread_name_prefix="semcond-verify")
        return Pending(self._pool.submit(fn, *args))

    def close(self) -> None:
        with self._lock:
            if self._pool is not None:
                self._pool.shutdown(wait=True)
                self._pool = None
