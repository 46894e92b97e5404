"""``sensor_msgs/Image`` read straight from its serialized bytes (the node's raw image subscription).

rclpy's deserialization of a 640×480 bgr8 frame copies the pixels twice (CDR → C message → a Python
``array``) and takes ~0.7 ms on the dev machine; a raw subscription hands the callback the serialized bytes
(one copy) and :func:`parse_image` reads the fields and returns the pixels as a *view* of those bytes
(``np.frombuffer``, read-only), with the same fields as the message, so the node's converters
(:func:`semcond_core.frame_policy.prepare_image_message`) take it unchanged and refuse exactly what they refuse
for a deserialized message.

Layout (OMG CDR, little- or big-endian encapsulation; XCDR2's plain encapsulations give the same layout for
this type, which has no 8-byte fields): ``int32 sec, uint32 nanosec, string frame_id, uint32 height, uint32 width,
string encoding, uint8 is_bigendian, uint32 step, sequence<uint8> data``, each item aligned to its size counted
from the end of the 4-byte encapsulation header; a string is a uint32 length (with the terminating NUL) and its
bytes. Anything else (another encapsulation, a length that runs past the buffer) raises :class:`RawFormatError`,
and the caller deserializes the bytes the ordinary way. No ROS import at module level.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Any

import numpy as np

#: encapsulation id → struct byte order: CDR_BE, CDR_LE, PLAIN_CDR2_BE, PLAIN_CDR2_LE
ENCAPSULATIONS = {b"\x00\x00": ">", b"\x00\x01": "<", b"\x00\x06": ">", b"\x00\x07": "<"}


class RawFormatError(ValueError):
    """The bytes are not a serialized Image this module reads (the caller falls back to rclpy)."""


@dataclass(frozen=True)
class RawHeader:
    stamp: Any          # builtin_interfaces/Time (made by the caller's ``make_stamp``) or (sec, nanosec)
    frame_id: str


@dataclass(frozen=True)
class RawImage:
    """The fields of a ``sensor_msgs/Image``; ``data`` is a read-only uint8 view of the serialized bytes."""

    header: RawHeader
    height: int
    width: int
    encoding: str
    is_bigendian: int
    step: int
    data: np.ndarray


class _Reader:
    def __init__(self, buf: bytes | memoryview, order: str) -> None:
        self.buf, self.order, self.pos = buf, order, 4   # items are aligned from the end of the header

    def _align(self, n: int) -> None:
        self.pos += (-(self.pos - 4)) % n

    def _need(self, n: int) -> None:
        if n < 0 or self.pos + n > len(self.buf):
            raise RawFormatError(f"serialized Image truncated at byte {self.pos} (needs {n} more of {len(self.buf)})")

    def u32(self, fmt: str = "I") -> int:
        self._align(4)
        self._need(4)
        (v,) = struct.unpack_from(self.order + fmt, self.buf, self.pos)
        self.pos += 4
        return int(v)

    def u8(self) -> int:
        self._need(1)
        v = self.buf[self.pos]
        self.pos += 1
        return int(v)

    def string(self) -> str:
        n = self.u32()
        self._need(n)
        raw = bytes(self.buf[self.pos: self.pos + n])
        self.pos += n
        if n == 0:
            return ""
        if raw[-1:] != b"\x00":
            raise RawFormatError("serialized Image string without its terminating NUL")
        try:
            return raw[:-1].decode("utf-8")
        except UnicodeDecodeError as err:
            raise RawFormatError(f"serialized Image string is not UTF-8: {err}") from None


def parse_image(buf: bytes | memoryview, make_stamp=None) -> RawImage:
    """The fields of a serialized ``sensor_msgs/Image`` (``data`` a view of ``buf``). ``make_stamp(sec, nanosec)``
    builds the header stamp (default: the tuple). Raises :class:`RawFormatError` when ``buf`` is not one."""
    order = ENCAPSULATIONS.get(bytes(buf[:2]))
    if order is None or len(buf) < 4:
        raise RawFormatError(f"unknown CDR encapsulation {bytes(buf[:4])!r}")
    r = _Reader(buf, order)
    sec, nanosec = r.u32("i"), r.u32()
    frame_id = r.string()
    height, width = r.u32(), r.u32()
    encoding = r.string()
    is_bigendian = r.u8()
    step = r.u32()
    n = r.u32()
    r._need(n)
    data = np.frombuffer(buf, dtype=np.uint8, count=n, offset=r.pos)
    stamp = make_stamp(sec, nanosec) if make_stamp is not None else (sec, nanosec)
    return RawImage(RawHeader(stamp, frame_id), height, width, encoding, is_bigendian, step, data)
