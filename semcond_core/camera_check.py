"""CameraInfo intrinsics checked against the images they will be used with.

A CameraInfo is first checked on its own (:func:`check_intrinsics`: principal point well inside the
declared image, plausible focal lengths), then — when the next image arrives — against that image
(:func:`camera_for_image`: same size, or the same aspect ratio and then scaled exactly). One that
fails is refused with a reason (``principal_point``, ``focal``, ``camera_info_size``) and the previous
good one stays in use (:class:`CameraSelector`). So the blame lands on the CameraInfo, not on the
images, and a pose computed with intrinsics that do not fit the image is never produced.

The map's camera is used only while no CameraInfo has arrived at all. Once the camera's own CameraInfo
has been refused and no earlier one was good, the camera on this topic is evidently not described by
anything we can trust — it may not be the map's camera — so its frames are refused
(``camera_info_refused``) rather than localized with a guess: a pose we publish must be right.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass

from .datasets.bag import ConversionError
from .types import Camera


@dataclass(frozen=True)
class CameraCheckConfig:
    #: the principal point may lie at most this fraction of the image side from the image centre
    #: (0.5 = anywhere inside the image; real cameras are within a few percent)
    max_principal_offset: float = 0.25
    #: fx / fy (and fy / fx) at most this (square pixels give 1)
    max_focal_ratio: float = 3.0
    #: relative difference of the two scale factors below which an image is a resized copy of the camera's
    aspect_tolerance: float = 0.01


def check_intrinsics(camera: Camera, config: CameraCheckConfig = CameraCheckConfig()) -> None:
    """Raise :class:`ConversionError` (``principal_point`` | ``focal``) for intrinsics that cannot
    belong to an image of the camera's declared size."""
    K = camera.K
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    w, h = camera.width, camera.height
    off_x, off_y = abs(cx - (w - 1) / 2) / w, abs(cy - (h - 1) / 2) / h
    if max(off_x, off_y) > config.max_principal_offset:
        raise ConversionError("principal_point", f"camera_info principal point ({cx:.1f}, {cy:.1f}) is too far from "
                                                 f"the centre of its {w}x{h} image (more than "
                                                 f"{config.max_principal_offset:.0%} of the side): K does not "
                                                 "belong to this image size")
    ratio = max(fx / fy, fy / fx)
    if ratio > config.max_focal_ratio:
        raise ConversionError("focal", f"camera_info focal lengths fx={fx:g}, fy={fy:g} differ by {ratio:.1f}x "
                                       f"(more than {config.max_focal_ratio:g}x): not a real camera")


def camera_for_image(camera: Camera, width: int, height: int,
                     config: CameraCheckConfig = CameraCheckConfig()) -> Camera:
    """``camera`` for a ``width``×``height`` image: itself, or scaled exactly when only the resolution
    differs; :class:`ConversionError` ``camera_info_size`` when the aspect ratio differs."""
    if (camera.width, camera.height) == (width, height):
        return camera
    sx, sy = width / camera.width, height / camera.height
    if abs(sx - sy) > config.aspect_tolerance * max(sx, sy):
        raise ConversionError("camera_info_size", f"camera is {camera.width}x{camera.height} but the image is "
                                                  f"{width}x{height} (another aspect ratio)")
    return camera.scaled(sx, sy)


@dataclass(frozen=True)
class CameraChoice:
    """The camera to use for one image, where it came from, and the CameraInfo refused on the way."""

    camera: Camera                      # at the image's size
    source: str                         # "camera_info" | "map"
    refused: ConversionError | None = None   # refused now, against this image (count it)
    latest_refused: str = ""            # reason the latest CameraInfo was refused when offered (counted then)

    @property
    def note(self) -> str:
        using = "the last good camera_info" if self.source == "camera_info" else "the map's camera"
        if self.refused is not None:
            return f"camera_info refused ({self.refused.reason}), using {using}"
        if self.latest_refused:
            return f"latest camera_info refused ({self.latest_refused}), using {using}"
        return ""


class CameraSelector:
    """The latest CameraInfo that fits the images (thread-safe: offered by a callback, used by a worker).

    :meth:`offer` checks a new CameraInfo's own consistency (raising refuses it at once); it becomes the
    current camera when the next image fits it (:meth:`select`). When it does not fit but the current one
    (or the map's camera) does, the new one is refused (``camera_info_size``) and the fitting one used;
    when nothing fits the image itself is refused (``size_mismatch``).
    """

    def __init__(self, map_camera: Camera | None, config: CameraCheckConfig = CameraCheckConfig()) -> None:
        self.map_camera = map_camera
        self.config = config
        self._lock = threading.Lock()
        self._pending: Camera | None = None
        self._good: Camera | None = None
        self._offer_refused = ""
        self._distrust = ""   # why the last refused CameraInfo was refused, until one is good

    @property
    def current(self) -> Camera | None:
        with self._lock:
            return self._good

    def offer(self, camera: Camera) -> None:
        try:
            check_intrinsics(camera, self.config)
        except ConversionError as err:
            with self._lock:
                self._offer_refused = self._distrust = err.reason
            raise
        with self._lock:
            self._offer_refused = ""
            self._pending = None if camera == self._good else camera

    def select(self, width: int, height: int) -> CameraChoice:
        with self._lock:
            pending, self._pending = self._pending, None
            good, latest_refused = self._good, self._offer_refused
        refused: ConversionError | None = None
        if pending is not None:
            try:
                cam = camera_for_image(pending, width, height, self.config)
                with self._lock:
                    self._good, self._distrust = pending, ""
                return CameraChoice(cam, "camera_info")
            except ConversionError as err:
                refused = err
                with self._lock:
                    self._distrust = err.reason
        with self._lock:
            reason = self._distrust
        if good is None and reason:
            raise ConversionError("camera_info_refused",
                                  f"the camera_info was refused ({reason}) and no earlier one was good: not "
                                  "localizing with the map's camera, which may not be this camera's; publish a "
                                  "camera_info that fits the images")
        for source, cam in (("camera_info", good), ("map", self.map_camera)):
            if cam is None:
                continue
            try:
                return CameraChoice(camera_for_image(cam, width, height, self.config), source, refused,
                                    latest_refused)
            except ConversionError:
                continue
        have = pending or good or self.map_camera
        if have is None:
            raise ConversionError("no_camera", "no camera_info received and the map has no camera")
        raise ConversionError("size_mismatch", f"image is {width}x{height} but the camera is "
                                               f"{have.width}x{have.height} (different aspect ratio)")
