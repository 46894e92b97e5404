"""Image size from a compressed image's header (JPEG, PNG), read without decoding the pixels.

Used to refuse a decompression bomb (a small message that decodes to gigapixels) before
``cv2.imdecode`` allocates it. Other formats return ``None`` (the size is then checked after decoding).
"""
from __future__ import annotations

import struct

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


def jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a JPEG's start-of-frame segment, or None when it is not a readable JPEG header."""
    if len(data) < 4 or data[:2] != b"\xff\xd8":
        return None
    i, end = 2, min(len(data), _MAX_SCAN)
    while i + 4 <= end:
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0x01, *range(0xD0, 0xD8)):  # markers without a length
            i += 2
            continue
        length = struct.unpack(">H", data[i + 2:i + 4])[0]
        if marker in _SOF_MARKERS:
            if i + 9 > len(data):
                return None
            h, w = struct.unpack(">HH", data[i + 5:i + 9])
            return (int(w), int(h)) if h > 0 else None  # height 0: defined later by a DNL marker
        if length < 2:
            return None
        i += 2 + length
    return None


def compressed_image_size(buf: np.ndarray | bytes) -> tuple[int, int] | None:
    """(width, height) a JPEG or PNG declares, else None."""
    head = bytes(memoryview(buf)[:_MAX_SCAN]) if not isinstance(buf, bytes) else buf[:_MAX_SCAN]
    return png_size(head) or jpeg_size(head)
