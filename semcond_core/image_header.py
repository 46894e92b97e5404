"""Image size from a compressed image's header (JPEG, PNG), read without decoding the pixels; a JPEG cut short.

Used to refuse a decompression bomb (a small message that decodes to gigapixels) before
``cv2.imdecode`` allocates it. Other formats return ``None`` (the size is then checked after decoding).
"""
from __future__ import annotations

import struct
from typing import Iterator

import numpy as np

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
#: JPEG start-of-frame markers (baseline, progressive, lossless, ...): not DHT (C4), JPG (C8), DAC (CC)
_SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
_MAX_SCAN = 1 << 20  # a JPEG frame header lies within the first segments; stop looking after 1 MiB


def png_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a PNG's IHDR chunk, or None when ``data`` is not a PNG."""
    if len(data) < 24 or data[:8] != _PNG_SIGNATURE or data[12:16] != b"IHDR":
        return None
    w, h = struct.unpack(">II", data[16:24])
    return int(w), int(h)


def _jpeg_segments(data: bytes, end: int) -> Iterator[tuple[int, int, int]]:
    """(marker, offset, length) of a JPEG's segments from the one after SOI, read by their lengths up to ``end``;
    stops at a byte that is not a marker (the entropy-coded data after an SOS, or a malformed file) or a length < 2
    (yielded first)."""
    i = 2
    while i + 4 <= end:
        if data[i] != 0xFF:
            return
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0x01, *range(0xD0, 0xD8)):  # markers without a length
            i += 2
            continue
        length = struct.unpack(">H", data[i + 2:i + 4])[0]
        yield marker, i, length
        if length < 2:
            return
        i += 2 + length


def jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a JPEG's start-of-frame segment, or None when it is not a readable JPEG header."""
    if len(data) < 4 or data[:2] != b"\xff\xd8":
        return None
    for marker, i, length in _jpeg_segments(data, min(len(data), _MAX_SCAN)):
        if marker in _SOF_MARKERS:
            if i + 9 > len(data):
                return None
            h, w = struct.unpack(">HH", data[i + 5:i + 9])
            return (int(w), int(h)) if h > 0 else None  # height 0: defined later by a DNL marker
        if length < 2:
            return None
    return None


def jpeg_cut_short(data: bytes | np.ndarray) -> bool:
    """True when a JPEG's data ends before its end-of-image marker (EOI): a file cut short by an interrupted copy
    or download, which ``cv2`` decodes without an error, the missing rows grey. In the entropy-coded data after
    the first scan header an 0xFF byte is always stuffed (FF 00) or a marker, so FF D9 there is the EOI; it is
    searched from the end, where it lies (a whole JPEG: one step; the forward search stopped at every stuffed
    0xFF, ~0.1 ms for 100 KB), and what follows it (a motion photo's video) changes nothing; an EXIF thumbnail's
    own EOI (inside its APP1 segment, skipped by length) is not looked at. False for other formats and for a
    header this cannot walk. ``data`` may be a uint8 array (a message's buffer): a JPEG's is copied to bytes."""
    if len(data) < 4 or bytes(data[:2]) != b"\xff\xd8":
        return False
    if not isinstance(data, bytes):
        data = bytes(memoryview(data))
    for marker, i, length in _jpeg_segments(data, len(data)):
        if marker == 0xDA:  # start of scan
            return data.rfind(b"\xff\xd9", i + 2 + length) < 0
    return False


def compressed_image_size(buf: np.ndarray | bytes) -> tuple[int, int] | None:
    """(width, height) a JPEG or PNG declares, else None."""
    head = bytes(memoryview(buf)[:_MAX_SCAN]) if not isinstance(buf, bytes) else buf[:_MAX_SCAN]
    return png_size(head) or jpeg_size(head)
