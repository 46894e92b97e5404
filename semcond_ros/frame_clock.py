"""Per-frame timestamps of the localizer node's frame path (node parameter ``profile``, a debug aid).

With ``profile`` on, every frame carries a :class:`FrameClock` from the image callback to the pose publish:
each step of the path (conversion, queue hand-off, camera selection, extraction, localization, building and
publishing the pose messages, the counters) adds a mark with :func:`time.perf_counter_ns`, and
``~/frame_status`` reports them as ``prof_<mark>_ms`` (milliseconds since the callback was entered), the
extraction's own stages as ``prof_dur_<stage>_ms``, the publisher's DDS write and the DDS receipt to the callback
as ``prof_before_source_to_callback_ms`` / ``prof_before_receipt_to_callback_ms``, next to
``prof_gc_ms`` / ``prof_gc_collections`` (the garbage collector's time during the frame, :class:`GcMeter`).
``benchmarks/node_profile.py`` reads them. With ``profile`` off (the default) no clock is made and the
frame path does nothing extra. No ROS here.
"""
from __future__ import annotations

import gc
import threading
import time
from dataclasses import dataclass, field

PREFIX = "prof_"


@dataclass
class FrameClock:
    """Named ``perf_counter_ns`` marks of one frame, relative to ``t0_ns`` (the callback's entry)."""

    t0_ns: int = field(default_factory=time.perf_counter_ns)
    marks: list[tuple[str, int]] = field(default_factory=list)
    parts: dict[str, float] = field(default_factory=dict)   # the extraction's own stages (ms)
    before: dict[str, float] = field(default_factory=dict)  # spans that end at t0 (DDS → callback, ms)

    def mark(self, name: str) -> None:
        self.marks.append((name, time.perf_counter_ns()))

    def values(self) -> dict[str, str]:
        """``prof_<mark>_ms`` → milliseconds since ``t0_ns`` (formatted, for DiagnosticStatus values)."""
        return {f"{PREFIX}{name}_ms": f"{(t - self.t0_ns) * 1e-6:.3f}" for name, t in self.marks}


class GcMeter:
    """Time the cyclic garbage collector spends, whichever thread triggers it (``gc.callbacks``).

    ``take()`` returns (milliseconds, collections) since the previous ``take()`` and resets them."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._start: dict[int, int] = {}
        self._ns = 0
        self._count = 0
        gc.callbacks.append(self._on_gc)

    def _on_gc(self, phase: str, info: dict) -> None:
        now = time.perf_counter_ns()
        tid = threading.get_ident()
        with self._lock:
            if phase == "start":
                self._start[tid] = now
            elif tid in self._start:
                self._ns += now - self._start.pop(tid)
                self._count += 1

    def take(self) -> tuple[float, int]:
        with self._lock:
            out = (self._ns * 1e-6, self._count)
            self._ns, self._count = 0, 0
            return out

    def close(self) -> None:
        if self._on_gc in gc.callbacks:
            gc.callbacks.remove(self._on_gc)
