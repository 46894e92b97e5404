"""Rate-limited logging per key (e.g. per input topic and reason), so every kind is logged at least once.

One shared throttle (what rclpy's ``throttle_duration_sec`` gives per call site) hides every kind but
the first in a burst of different problems. :class:`KeyedThrottle` keeps one window per key: the first
occurrence of a key is always let through, later ones at most once per ``period_s``, with the number
suppressed since the last line. :func:`message_kind` turns a message into a key part that tells kinds
apart (``'foo'`` vs ``'yuv422'`` encodings) but not mere numbers (sizes, offsets).
"""
from __future__ import annotations

import re
import threading
import time
from typing import Callable, Hashable


class KeyedThrottle:
    def __init__(self, period_s: float = 5.0, clock: Callable[[], float] = time.monotonic,
                 max_keys: int = 1024) -> None:
        self.period_s = float(period_s)
        self._clock = clock
        self._max_keys = int(max_keys)
        self._lock = threading.Lock()
        self._last: dict[Hashable, float] = {}
        self._suppressed: dict[Hashable, int] = {}

    def allow(self, key: Hashable) -> int | None:
        """None when the line for ``key`` is to be suppressed now; else the number of lines suppressed
        for ``key`` since the last one let through (0 the first time)."""
        now = self._clock()
        with self._lock:
            last = self._last.get(key)
            if last is not None and now - last < self.period_s:
                self._suppressed[key] = self._suppressed.get(key, 0) + 1
                return None
            if last is None and len(self._last) >= self._max_keys:  # bounded memory under key floods
                oldest = min(self._last, key=self._last.__getitem__)
                self._last.pop(oldest)
                self._suppressed.pop(oldest, None)
            self._last[key] = now
            return self._suppressed.pop(key, 0)

    @staticmethod
    def suffix(suppressed: int) -> str:
        return f" ({suppressed} more like this since the last report)" if suppressed else ""


def message_kind(text: str, length: int = 80) -> str:
    """``text`` with every number replaced by ``#``, cut to ``length``: the same kind of problem with
    other sizes gives the same key, another encoding or model name another one."""
    return re.sub(r"\d+(\.\d+)?", "#", str(text))[:length]
