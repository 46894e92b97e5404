"""Processing-size policy for query frames: bounded time and memory whatever size a camera sends.

A frame whose long side exceeds the *processing side* — the ``max_image_side`` setting, or by default
the long side of the map's images — is shrunk (``cv2.INTER_AREA``) to it before anything else runs,
so a 12 MP camera costs what a map-sized frame costs. The intrinsics follow exactly: the frame is
resized by ``sx = w'/w`` and ``sy = h'/h`` (rounded sizes, so the two may differ slightly) with the
pixel-centre convention ``c' = (c + 0.5)·s − 0.5`` of both ``cv2.resize`` and
:meth:`~semcond_core.types.Camera.scaled` (large reductions first drop < k right/bottom edge pixels so
that k×k blocks can be averaged fast; that crop keeps K, see :func:`shrink`). Shrinking works on the message's own pixels (a zero-copy
view, native channel order), so the full-resolution frame is never copied.

Frames above the hard bound (:data:`~semcond_core.datasets.bag.MAX_PIXELS` pixels, or a side above
:data:`~semcond_core.datasets.bag.MAX_IMAGE_SIDE`) are refused by the size checks of the decoders,
before anything is allocated for them.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, Callable, Iterable

import numpy as np

from .datasets.bag import (ENCODINGS, MAX_IMAGE_SIDE, MAX_PIXELS, check_image_size, compressed_to_bgr8,  # noqa: F401
                           image_to_numpy, to_bgr8)
from .image_header import compressed_image_size
from .types import Camera


@dataclass(frozen=True)
class PreparedFrame:
    """A frame ready for extraction: ``image`` (uint8 BGR or grey) and how it was made from the frame
    the camera sent: the top-left ``used_size`` region of the ``original_size`` frame, resized."""

    image: np.ndarray
    original_size: tuple[int, int]          # (width, height) as received
    used_size: tuple[int, int] | None = None  # (width, height) of the top-left region resized; None = all

    @property
    def size(self) -> tuple[int, int]:
        return int(self.image.shape[1]), int(self.image.shape[0])

    @property
    def resized(self) -> bool:
        return self.size != self.original_size

    def camera(self, camera_at_original: Camera) -> Camera:
        """The camera of ``image``, from the camera of the frame as received (exact: cropping the right
        and bottom edges keeps K, resizing scales it with the pixel-centre convention)."""
        (w, h), (nw, nh) = self.original_size, self.size
        if (camera_at_original.width, camera_at_original.height) != (w, h):
            raise ValueError(f"camera is {camera_at_original.width}x{camera_at_original.height}, "
                             f"the frame was {w}x{h}")
        uw, uh = self.used_size or (w, h)
        cam = camera_at_original if (uw, uh) == (w, h) else replace(camera_at_original, width=uw, height=uh)
        return cam if (nw, nh) == (uw, uh) else cam.scaled(nw / uw, nh / uh)


def processing_side(map_cameras: Iterable[Camera], max_image_side: int = 0) -> int:
    """The long side frames are shrunk to: ``max_image_side`` when > 0, else the map images' longest side
    (0 = no limit when neither is known)."""
    if int(max_image_side) > 0:
        return int(max_image_side)
    sides = [max(int(c.width), int(c.height)) for c in map_cameras]
    return max(sides) if sides else 0


def processing_size(width: int, height: int, max_side: int) -> tuple[int, int]:
    """(w', h') of a ``width``×``height`` frame whose long side is brought down to ``max_side`` (never up)."""
    long_side = max(width, height)
    if max_side <= 0 or long_side <= max_side:
        return int(width), int(height)
    s = max_side / long_side
    return max(1, round(width * s)), max(1, round(height * s))


def shrink(arr: np.ndarray, max_side: int) -> tuple[np.ndarray, tuple[int, int]]:
    """``arr`` (H, W[, C], uint8/uint16, any row stride) with its long side brought down to ``max_side``,
    and the (width, height) of the top-left region it was made from.

    Area interpolation. A large reduction first averages k×k blocks (k = the integer part of the
    reduction; OpenCV's fast path, ~10× cheaper than a fractional area resize of a 48 MP frame) on the
    region whose sides are multiples of k — at most k − 1 columns and rows, less than one output pixel,
    are dropped on the right and bottom edges, which keeps K — then resizes the small result."""
    import cv2

    h, w = arr.shape[:2]
    if processing_size(w, h, max_side) == (w, h):
        return arr, (int(w), int(h))
    if arr.strides[-1] != arr.itemsize or (arr.ndim == 3 and arr.strides[1] != arr.itemsize * arr.shape[2]):
        arr = np.ascontiguousarray(arr)  # cv2 needs packed pixels; rows may be padded
    used = (int(w), int(h))
    k = max(w, h) // max_side
    if k >= 2:
        used = ((w // k) * k, (h // k) * k)
        arr = cv2.resize(arr[:used[1], :used[0]], (used[0] // k, used[1] // k), interpolation=cv2.INTER_AREA)
    nw, nh = processing_size(arr.shape[1], arr.shape[0], max_side)
    if (nw, nh) != (arr.shape[1], arr.shape[0]):
        arr = cv2.resize(arr, (nw, nh), interpolation=cv2.INTER_AREA)
    return arr, used


def prepare(arr: np.ndarray, order: str, max_side: int) -> PreparedFrame:
    """Shrink (in the source channel order, before any copy) then convert to uint8 BGR / grey."""
    h, w = arr.shape[:2]
    small, used = shrink(arr, max_side)
    return PreparedFrame(to_bgr8(small, order), (int(w), int(h)), None if used == (w, h) else used)


def prepare_image_message(msg: Any, max_side: int, fallback: Callable[[Any], np.ndarray]) -> PreparedFrame:
    """``sensor_msgs/Image`` (any object with its fields) → :class:`PreparedFrame`.

    Encodings of :data:`ENCODINGS` are read as a view of the message's buffer and shrunk there; others
    go through ``fallback`` (e.g. cv_bridge), after the size bound is checked."""
    enc = str(msg.encoding)
    if enc in ENCODINGS:
        return prepare(image_to_numpy(msg), ENCODINGS[enc][2], max_side)
    check_image_size(int(msg.width), int(msg.height), f"{enc} image")
    return prepare_decoded(fallback(msg), max_side)


def prepare_decoded(image: np.ndarray, max_side: int) -> PreparedFrame:
    """An already decoded uint8 BGR / grey image (compressed input, cv_bridge) → :class:`PreparedFrame`."""
    order = "mono" if image.ndim == 2 else "bgr"
    return prepare(image, order, max_side)


def prepare_compressed(msg: Any, max_side: int) -> PreparedFrame:
    """``sensor_msgs/CompressedImage`` → :class:`PreparedFrame`. The header's size is checked against the
    hard bound before decoding; a JPEG much larger than the processing side is decoded at 1/2, 1/4 or 1/8
    of its size (scaled DCT: a fraction of the time and memory of a full decode), cropped to whole
    f×f blocks (keeps K), then shrunk like any frame."""
    data = msg.data
    buf = data.reshape(-1).view(np.uint8) if isinstance(data, np.ndarray) else np.frombuffer(data, dtype=np.uint8)
    size = compressed_image_size(buf)
    f = 1
    if size is not None and max_side > 0 and bytes(buf[:2]) == b"\xff\xd8":  # a JPEG with a readable header
        check_image_size(size[0], size[1], f"compressed image ({getattr(msg, 'format', '')})")
        f = next((k for k in (8, 4, 2) if max(size) // k >= max_side), 1)
    if f == 1:
        return prepare_decoded(compressed_to_bgr8(msg), max_side)
    w, h = size
    img = compressed_to_bgr8(msg, reduce=f)
    if img.shape[1] < w // f or img.shape[0] < h // f:  # not what the header said: decode it plainly
        return prepare_decoded(compressed_to_bgr8(msg), max_side)
    img = img[: h // f, : w // f]
    small, (uw, uh) = shrink(img, max_side)
    return PreparedFrame(to_bgr8(small, "bgr"), (int(w), int(h)), (uw * f, uh * f))
