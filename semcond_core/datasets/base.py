"""Dataset value types: a :class:`PosedImage` (one frame: camera, pose, files) and a :class:`Dataset`
(an ordered, name-indexed tuple of frames), plus small parsing helpers shared by the loaders."""
from __future__ import annotations

import logging
import re
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Iterator, Mapping, Sequence

import numpy as np

from ..errors import DatasetError
from ..types import Camera, Pose

if TYPE_CHECKING:
    from ..camera_priors import CameraPrior

log = logging.getLogger(__name__)

#: depth values meaning "no measurement" in 16-bit depth maps (7-Scenes uses 65535, others 0)
INVALID_DEPTH_U16 = (0, 65535)
#: tolerance on ‖RᵀR − I‖∞ and |det R − 1| for a rotation read from a file (7-Scenes poses are off by ~2e-4)
ROTATION_TOL = 1e-2


@dataclass(frozen=True)
class PosedImage:
    """One frame. ``name`` is unique within its dataset and path-like (``seq-01/frame-000000.color.png``)."""

    name: str
    camera: Camera
    cam_from_world: Pose | None
    image_path: Path | None
    depth_path: Path | None = None
    depth_scale: float = 0.001  # metres per depth unit
    #: None: ``camera`` is a calibration (kept fixed); else a starting point refined by SfM
    camera_prior: CameraPrior | None = None

    def load_image(self) -> np.ndarray:
        """BGR uint8 (H, W, 3)."""
        if self.image_path is None:
            raise DatasetError(f"frame {self.name!r} has no image file")
        return read_color_image(self.image_path)

    def load_depth(self) -> np.ndarray | None:
        """Float32 depth in metres, 0 where invalid; None when the frame has no depth map."""
        if self.depth_path is None:
            return None
        import cv2

        raw = cv2.imread(str(self.depth_path), cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise DatasetError(f"cannot read depth map {self.depth_path} (missing or not an image file)")
        if raw.ndim != 2:
            raise DatasetError(f"depth map {self.depth_path} has {raw.shape[2]} channels, expected 1")
        if np.issubdtype(raw.dtype, np.integer):
            invalid = np.isin(raw, INVALID_DEPTH_U16) if raw.dtype == np.uint16 else raw == 0
            depth = raw.astype(np.float32) * np.float32(self.depth_scale)
        else:
            invalid = ~np.isfinite(raw) | (raw <= 0)
            depth = raw.astype(np.float32) * np.float32(self.depth_scale)
        depth[invalid] = 0.0
        return depth


@dataclass(frozen=True)
class Dataset:
    """An ordered collection of frames with unique names.

    ``splits`` (optional) maps ``"train"``/``"test"`` to sets of sequence names (first path component of a
    frame name, e.g. ``seq-01``); it is what :func:`~semcond_core.datasets.selection.select_frames` uses for
    the ``train``/``test`` selections.
    """

    kind: str
    root: Path
    images: tuple[PosedImage, ...]
    splits: Mapping[str, frozenset[str]] | None = None
    _index: dict[str, int] = field(init=False, repr=False, compare=False, hash=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "images", tuple(self.images))
        object.__setattr__(self, "root", Path(self.root))
        index: dict[str, int] = {}
        for i, im in enumerate(self.images):
            if im.name in index:
                raise DatasetError(f"dataset {self.root}: duplicate frame name {im.name!r}")
            index[im.name] = i
        object.__setattr__(self, "_index", index)

    def __len__(self) -> int:
        return len(self.images)

    def __iter__(self) -> Iterator[PosedImage]:
        return iter(self.images)

    def __getitem__(self, i: int) -> PosedImage:
        return self.images[i]

    def by_name(self, name: str) -> PosedImage:
        try:
            return self.images[self._index[name]]
        except KeyError:
            raise DatasetError(f"no frame named {name!r} in {self.kind} dataset {self.root}") from None

    def __contains__(self, name: object) -> bool:
        return name in self._index

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(im.name for im in self.images)

    @property
    def has_poses(self) -> bool:
        """True when the dataset is non-empty and every frame has a ground-truth pose."""
        return bool(self.images) and all(im.cam_from_world is not None for im in self.images)

    def select(self, selection: str) -> "Dataset":
        """The same dataset restricted to a frame selection (``all``, ``even``, ``every=3``, ``train``, ...)."""
        from .selection import select_frames

        sel = select_frames(self.images, selection, self.splits)
        if not sel:
            raise DatasetError(f"frame selection {selection!r} matched no frames of {self.kind} dataset {self.root}")
        return replace(self, images=sel)


# ----------------------------------------------------------------------------------------------- helpers

_NUM_RE = re.compile(r"(\d+)")


def natural_key(name: str) -> tuple:
    """Sort key that orders ``img2`` before ``img10``."""
    return tuple(int(tok) if tok.isdigit() else tok for tok in _NUM_RE.split(name))


def parse_floats(path: Path, line_no: int, line: str, expected: int | None = None) -> list[float]:
    """Floats of one text line, with a :class:`DatasetError` naming file and line when malformed."""
    toks = line.replace(",", " ").split()
    try:
        vals = [float(t) for t in toks]
    except ValueError:
        raise DatasetError(f"{path}, line {line_no}: expected numbers, got {line.strip()!r}") from None
    if expected is not None and len(vals) != expected:
        raise DatasetError(f"{path}, line {line_no}: expected {expected} values, got {len(vals)} ({line.strip()!r})")
    if not all(np.isfinite(vals)):
        raise DatasetError(f"{path}, line {line_no}: non-finite value in {line.strip()!r}")
    return vals


def data_lines(path: Path) -> list[tuple[int, str]]:
    """(1-based line number, text) of the non-empty, non-comment lines of a text file."""
    try:
        text = Path(path).read_text()
    except OSError as err:
        raise DatasetError(f"cannot read {path}: {err.strerror or err}") from None
    except UnicodeDecodeError:
        raise DatasetError(f"{path} is not a text file") from None
    return [(i + 1, ln) for i, ln in enumerate(text.splitlines()) if ln.strip() and not ln.lstrip().startswith("#")]


def check_rotation(R: np.ndarray, what: str) -> np.ndarray:
    """Validate a rotation read from a file and return the nearest exact rotation (SVD projection)."""
    R = np.asarray(R, dtype=np.float64)
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if not np.isfinite(err) or err > ROTATION_TOL or abs(det - 1.0) > ROTATION_TOL:
        raise DatasetError(f"{what}: not a rotation (max |RᵀR − I| = {err:.3g}, det = {det:.4g}); "
                           "expected a rigid transform")
    U, _, Vt = np.linalg.svd(R)
    Rn = U @ Vt
    if np.linalg.det(Rn) < 0:  # cannot happen once det≈1 was checked, kept for safety
        U[:, -1] *= -1
        Rn = U @ Vt
    return Rn


def read_intrinsics_file(path: Path) -> Camera:
    """Read ``intrinsics.txt``: one line ``fx fy cx cy width height`` (OpenCV pixel convention)."""
    lines = data_lines(path)
    if len(lines) != 1:
        raise DatasetError(f"{path}: expected one line 'fx fy cx cy width height', found {len(lines)} data lines")
    line_no, line = lines[0]
    fx, fy, cx, cy, w, h = parse_floats(path, line_no, line, expected=6)
    if fx <= 0 or fy <= 0 or w <= 0 or h <= 0 or w != int(w) or h != int(h):
        raise DatasetError(f"{path}, line {line_no}: focal lengths and size must be positive (size integer), "
                           f"got {line.strip()!r}")
    return Camera("PINHOLE", int(w), int(h), (fx, fy, cx, cy))


def write_intrinsics_file(path: Path, camera: Camera) -> None:
    K = camera.K
    Path(path).write_text(f"{K[0, 0]:.10g} {K[1, 1]:.10g} {K[0, 2]:.10g} {K[1, 2]:.10g} "
                          f"{camera.width} {camera.height}\n")


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image file, read from its header when possible."""
    try:
        from PIL import Image

        with Image.open(path) as im:
            return int(im.size[0]), int(im.size[1])
    except ImportError:  # pragma: no cover - PIL comes with matplotlib in the pinned env
        pass
    except Exception:
        raise DatasetError(f"cannot read image {path} (missing or not an image file)") from None
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DatasetError(f"cannot read image {path} (missing or not an image file)")
    return int(img.shape[1]), int(img.shape[0])


def read_color_image(path: str | Path) -> np.ndarray:
    """BGR uint8 (H, W, 3) of an image file (as ``cv2.imread``, EXIF orientation applied); a
    :class:`DatasetError` when it cannot be read, or when it is a JPEG cut short, which cv2 decodes without an
    error (only libjpeg's "Premature end of JPEG file" on stderr), the missing rows grey."""
    import cv2

    from ..image_header import jpeg_cut_short

    try:
        data = Path(path).read_bytes()
    except OSError:
        data = b""
    if jpeg_cut_short(data):
        raise DatasetError(f"image {path} is cut short (its JPEG data ends before the end-of-image marker: an "
                           "interrupted copy or download?); copy it again or leave it out")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if data else None
    if img is None:
        raise DatasetError(f"cannot read image {path} (missing or not an image file)")
    return img


def require_dir(path: str | Path, kind: str, hint: str) -> Path:
    p = Path(path).expanduser()
    if not p.is_dir():
        raise DatasetError(f"{kind} dataset directory {p} does not exist or is not a directory ({hint})")
    return p


def finish(kind: str, root: Path, images: Sequence[PosedImage], frames: str,
           splits: Mapping[str, frozenset[str]] | None = None) -> Dataset:
    """Build the dataset, apply the frame selection and refuse an empty result."""
    if not images:
        raise DatasetError(f"no frames found in {kind} dataset {root}")
    ds = Dataset(kind, root, tuple(sorted(images, key=lambda im: natural_key(im.name))), splits)
    return ds.select(frames)
