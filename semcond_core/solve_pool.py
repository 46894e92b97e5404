"""A few threads for the verifier's independent solves (pycolmap releases the GIL while it estimates).

:class:`SolvePool` runs callables on ``threads`` worker threads and hands back :class:`Pending` results,
read in the order the caller chooses, so the outcome is the same as calling them one after another;
with ``threads <= 1`` nothing runs until :meth:`Pending.result` is called, in the caller's thread.
The localizer submits a query's group PnPs before its merged PnP, so they run on the second core while
the merged pose is being solved (:meth:`semcond_core.verification.Verifier.prepare`).

A caller that has to wait does not idle (:meth:`Pending.result`): a result that no pool thread has started yet
is computed in the caller's thread, and while the one it waits for is running, the caller takes the pool's
other jobs that have not started (oldest first). Every job is a pure function of its arguments, so which
thread runs it changes no result; it only keeps a job from queueing behind long ones while a thread idles.
:meth:`Pending.cancel` drops a job that no thread has started (e.g. a re-solve whose frame is refused).
"""
from __future__ import annotations

import threading
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, Callable


class Pending:
    """A result that is computed by a pool thread (``future``) or, lazily, by the first :meth:`result` call
    (also when the caller takes a queued job from the pool: :meth:`take`)."""

    def __init__(self, future: Future | None = None, call: Callable[[], Any] | None = None,
                 pool: "SolvePool | None" = None, optional: bool = False) -> None:
        self._future, self._call, self._pool = future, call, pool
        self._done, self._value, self._error = False, None, None
        self.optional = optional           # may turn out unneeded (cancelled): taken by a waiting caller last

    def done(self) -> bool:
        """Whether :meth:`result` would return without waiting (a lazy call: once it has been made)."""
        if self._done:
            return True
        return self._future is not None and not self._future.cancelled() and self._future.done()

    def take(self) -> bool:
        """Compute this job in the calling thread if no pool thread has started it; True when it did (or had)."""
        if self._done:
            return True
        if self._future is None or self._future.cancel():
            self._future = None
            try:
                self._value = self._call()
            except Exception as err:           # raised where this result is read, not where it was taken
                self._error = err
            self._done, self._call = True, None
            return True
        return False

    def cancel(self) -> bool:
        """Drop the job if no thread has started it (its result is not needed); True when dropped."""
        return self._future is not None and self._future.cancel()

    def _settled(self) -> bool:
        """Computed, dropped, or lazy: nothing for the pool to run."""
        return self._done or self._future is None or self._future.done()

    def result(self) -> Any:
        if not self._done and not self.take():   # lazy, or queued: computed here
            if self._pool is not None:           # running: take the pool's queued jobs meanwhile
                self._pool.help(self)
            if not self._done:
                return self._future.result()
        if self._error is not None:
            raise self._error
        return self._value


class SolvePool:
    """``threads`` worker threads, started on first use (``threads <= 1``: none, everything lazy and inline)."""

    def __init__(self, threads: int = 2) -> None:
        self.threads = int(threads)
        self._pool: ThreadPoolExecutor | None = None
        self._lock = threading.Lock()
        self._queued: deque[Pending] = deque()

    def submit(self, fn: Callable[..., Any], *args: Any, optional: bool = False) -> Pending:
        """Run ``fn(*args)`` on a pool thread; ``optional``: a job the caller may :meth:`Pending.cancel` (a waiting
        caller takes it only when no other job is queued)."""
        if self.threads <= 1:
            return Pending(call=lambda: fn(*args))
        with self._lock:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(self.threads, thread_name_prefix="semcond-verify")
            pending = Pending(self._pool.submit(fn, *args), call=lambda: fn(*args), pool=self, optional=optional)
            self._queued.append(pending)
            while self._queued and self._queued[0]._settled():
                self._queued.popleft()
        return pending

    def help(self, waiting: Pending) -> None:
        """Until ``waiting`` is done, compute the queued jobs no thread has started in this thread: oldest first,
        the optional ones after the others."""
        while not waiting.done():
            with self._lock:
                free = [p for p in self._queued if p is not waiting and not p._settled() and not p._future.running()]
                job = next((p for p in free if not p.optional), None) or next(iter(free), None)
            if job is None or not job.take():
                if job is None:
                    return
                continue
            with self._lock:
                if job in self._queued:
                    self._queued.remove(job)

    def close(self) -> None:
        with self._lock:
            self._queued.clear()
            if self._pool is not None:
                self._pool.shutdown(wait=True)
                self._pool = None
