"""Synthetic indoor scene in the 7-Scenes layout: exact depth and poses, generated from a seed.

A room (default 6 × 5 × 3 m) with procedurally textured walls, floor and ceiling and several distinct
objects (yawed boxes, cylinders), each with its own palette and pattern, so that local features find
texture and a semantic backbone sees different "things". Frames are ray cast in numpy (analytic
ray–box/cylinder intersection, nearest hit), textured with trilinear mip-mapped lookups and Lambertian
shading from two point lights (view-independent, so the same surface point looks the same from every
frame). Depth is the exact z-depth of the hit.

Output of :func:`generate_scene` (read back by the 7-Scenes loader)::

    TrainSplit.txt ("sequence1")  TestSplit.txt ("sequence2")  intrinsics.txt  synthetic.json  scene.json
    seq-01/  mapping trajectory       frame-NNNNNN.color.png  .depth.png (uint16 mm)  .pose.txt (camera-to-world)
    seq-02/  test trajectory          + frame-NNNNNN.label.png (uint8 surface/object label, see scene.json)

``synthetic:NAME`` loads from ``$SEMCOND_CACHE/synthetic/NAME`` (default ``~/.cache/semcond``),
generating it first when missing or generated with another config/generator version.
"""
from __future__ import annotations

import colorsys
import json
import logging
import os
import re
import shutil
import uuid
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..errors import DatasetError
from ..types import Camera, Pose
from .base import Dataset, PosedImage, write_intrinsics_file
from .sevenscenes import load_7scenes, write_pose_file

log = logging.getLogger(__name__)

GENERATOR_VERSION = 3
TEXEL = 0.005          # metres per texel at mip level 0
MIP_LEVELS = 5
EPS = 1e-6
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
PRESETS: dict[str, dict] = {
    "small": {"n_map": 20, "n_test": 10},
    # repeated structure: identical posters along every wall, three distinct boxes
    "repeated": {"n_map": 40, "n_test": 24, "repeated": True, "n_boxes": 3, "n_cylinders": 0},
    "repeated-small": {"n_map": 24, "n_test": 12, "repeated": True, "n_boxes": 3, "n_cylinders": 0},
    # repeated-small (its seed: the same room and map frames) with its test loop sampled 8x denser (96 frames,
    # ~5 cm / ~4 deg apart; every 8th is a repeated-small test pose): a camera track at video rate
    "repeated-track": {"seed": zlib.crc32(b"repeated-small") & 0x7FFFFFFF, "n_map": 24, "n_test": 12,
                       "test_density": 8, "repeated": True, "n_boxes": 3, "n_cylinders": 0},
    "sfm": {"n_map": 36, "n_test": 0},   # dense loop for SfM without intrinsics
    # the same loop seen by a camera that no square-pixel, centred model describes (fy = 1.02 fx, principal
    # point 14 px right and 10 px up): for maps whose calibration is given after the fact (map align --camera)
    "sfm-calibrated": {"n_map": 36, "n_test": 8, "fy_scale": 1.02, "principal_offset": (14.0, -10.0)},
}


@dataclass(frozen=True)
class SyntheticConfig:
    seed: int = 0
    n_map: int = 60
    n_test: int = 30
    width: int = 640
    height: int = 480
    noise_std: float = 1.0          # Gaussian image noise, grey levels
    room: tuple[float, float, float] = (6.0, 5.0, 3.0)
    n_boxes: int = 10
    n_cylinders: int = 2
    #: all four walls made of one identical repeated panel (a framed poster every ``repeat_period`` m, see
    #: :func:`_repeated_surface`), so that several places look the same locally; the floor, the ceiling
    #: and a few objects tell them apart
    repeated: bool = False
    repeat_period: float = 1.0      # metres between identical panels
    #: test frames per ``n_test`` step along the same test loop (the room, objects included, is the one of
    #: ``test_density=1``): a denser camera track through the same scene
    test_density: int = 1
    #: the camera: fy = fy_scale · fx, principal point offset (px) from the image centre (1.0, (0, 0): square
    #: pixels, centred)
    fy_scale: float = 1.0
    principal_offset: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        if self.n_map < 1 or self.n_test < 0 or self.width < 16 or self.height < 16 or self.test_density < 1:
            raise ValueError(f"invalid synthetic config {self}")
        object.__setattr__(self, "room", tuple(float(v) for v in self.room))
        object.__setattr__(self, "principal_offset", tuple(float(v) for v in self.principal_offset))

    @property
    def camera(self) -> Camera:
        """fx = fy = 525 at 640 px width (scaled with the width), principal point at the image centre (then
        ``fy_scale`` and ``principal_offset`` applied)."""
        f = 525.0 * self.width / 640.0
        dx, dy = self.principal_offset
        return Camera("PINHOLE", self.width, self.height, (f, f * self.fy_scale, (self.width - 1) / 2 + dx,
                                                           (self.height - 1) / 2 + dy))

    def to_json(self) -> str:
        cfg = asdict(self)
        if not self.repeated:   # the default scene keeps its identity (and its cache) from before the option
            cfg.pop("repeated")
            cfg.pop("repeat_period")
        if self.test_density == 1:   # likewise
            cfg.pop("test_density")
        if self.fy_scale == 1.0 and self.principal_offset == (0.0, 0.0):   # likewise
            cfg.pop("fy_scale")
            cfg.pop("principal_offset")
        return json.dumps({"generator_version": GENERATOR_VERSION, "config": cfg}, sort_keys=True)


def config_for_name(name: str) -> SyntheticConfig:
    """Preset for a cache name: ``small`` → 20 mapping + 10 test frames, else defaults; seed = crc32(name)."""
    return SyntheticConfig(**{"seed": zlib.crc32(name.encode()) & 0x7FFFFFFF, **PRESETS.get(name, {})})


# ----------------------------------------------------------------------------------------- textures

def _noise(rng: np.random.Generator, h: int, w: int, cell: float, ch: int = 1) -> np.ndarray:
    """Smooth value noise (≈ unit variance) with features of about ``cell`` texels, shape (h, w, ch)."""
    import cv2

    cell = max(float(cell), 1.5)
    gh, gw = int(np.ceil(h / cell)) + 3, int(np.ceil(w / cell)) + 3
    grid = rng.standard_normal((gh, gw, ch)).astype(np.float32)
    up = cv2.resize(grid, (int(round(gw * cell)), int(round(gh * cell))), interpolation=cv2.INTER_CUBIC)
    up = up.reshape(up.shape[0], up.shape[1], ch)
    o = int(cell)
    return up[o:o + h, o:o + w]


def _fbm(rng, h, w, cells=(160.0, 40.0, 10.0, 3.0), amps=(1.0, 0.5, 0.3, 0.2), ch=1) -> np.ndarray:
    return sum(a * _noise(rng, h, w, c, ch) for c, a in zip(cells, amps))


def _hsv(h: float, s: float, v: float) -> np.ndarray:
    r, g, b = colorsys.hsv_to_rgb(h % 1.0, float(np.clip(s, 0, 1)), float(np.clip(v, 0, 1)))
    return np.array([b, g, r], dtype=np.float32)  # BGR


def _palette(rng, hue: float, n: int = 4) -> list[np.ndarray]:
    cols = [_hsv(hue, rng.uniform(0.5, 0.9), rng.uniform(0.45, 0.9))]
    cols.append(_hsv(hue + rng.uniform(-0.06, 0.06), rng.uniform(0.2, 0.6), rng.uniform(0.15, 0.4)))
    cols.append(_hsv(hue + 0.5 + rng.uniform(-0.1, 0.1), rng.uniform(0.4, 0.9), rng.uniform(0.6, 1.0)))
    while len(cols) < n:
        cols.append(_hsv(hue + rng.uniform(-0.15, 0.15), rng.uniform(0.1, 0.9), rng.uniform(0.2, 1.0)))
    return cols


_FONTS = (0, 1, 2, 3, 4, 6, 7)  # cv2.FONT_HERSHEY_*
_CHARS = "ABCDEFGHJKLMNPQRSTUVWXYZ0123456789#%&+-=?"


def _text(img: np.ndarray, rng, n: int, color: np.ndarray, scale=(0.4, 1.3)) -> None:
    """Stamp ``n`` random text-like strings (OpenCV draws text on uint8 only: draw a mask, then blend)."""
    import cv2

    h, w = img.shape[:2]
    for _ in range(n):
        s = "".join(rng.choice(list(_CHARS), size=int(rng.integers(2, 9))))
        font = int(rng.choice(_FONTS))
        fs = float(rng.uniform(*scale))
        th = int(rng.integers(1, 4))
        (tw, tht), base = cv2.getTextSize(s, font, fs, th)
        if tw + 4 >= w or tht + base + 4 >= h:
            continue
        x, y = int(rng.integers(2, w - tw - 2)), int(rng.integers(tht + 2, h - base - 2))
        y0, y1, x0, x1 = y - tht - 2, y + base + 2, x - 2, x + tw + 2
        mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
        cv2.putText(mask, s, (2, tht + 2), font, fs, 255, th, cv2.LINE_AA)
        a = (mask.astype(np.float32) / 255.0)[..., None]
        col = color if rng.random() < 0.7 else _hsv(rng.random(), 0.8, rng.uniform(0.2, 0.9))
        img[y0:y1, x0:x1] = img[y0:y1, x0:x1] * (1 - a) + col * a


def _blobs(img: np.ndarray, rng, n: int, colors, rmin: float, rmax: float) -> None:
    import cv2

    h, w = img.shape[:2]
    for _ in range(n):
        c = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        ax = (max(1, int(rng.uniform(rmin, rmax))), max(1, int(rng.uniform(rmin, rmax))))
        col = colors[int(rng.integers(len(colors)))] * rng.uniform(0.8, 1.15)
        cv2.ellipse(img, c, ax, float(rng.uniform(0, 180)), 0, 360, tuple(float(v) for v in col), -1, cv2.LINE_AA)


def _scribbles(img: np.ndarray, rng, n: int, colors) -> None:
    import cv2

    h, w = img.shape[:2]
    for _ in range(n):
        k = int(rng.integers(3, 8))
        p0 = rng.uniform([0, 0], [w, h])
        pts = (p0 + np.cumsum(rng.normal(0, 15, (k, 2)), axis=0)).astype(np.int32)
        col = colors[int(rng.integers(len(colors)))]
        cv2.polylines(img, [pts], False, tuple(float(v) for v in col), int(rng.integers(1, 4)), cv2.LINE_AA)


def _pattern(rng, h: int, w: int, style: str, colors) -> np.ndarray:
    """A textured panel of one style; every style is broken up by noise, blobs and text marks."""
    import cv2

    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    base, dark, accent = colors[0], colors[1], colors[2]
    img = np.empty((h, w, 3), np.float32)
    img[:] = base
    if style == "stripes":
        ang = rng.uniform(0, np.pi)
        coord = xx * np.cos(ang) + yy * np.sin(ang) + 12 * _noise(rng, h, w, 60)[..., 0]
        period = rng.uniform(18, 50)
        band = np.floor(coord / period).astype(np.int64)
        lut = np.stack([colors[i % len(colors)] * rng.uniform(0.8, 1.1) for i in range(7)])
        img = lut[band % 7]
    elif style == "checker":
        cell = rng.uniform(20, 45)
        chk = ((np.floor(xx / cell) + np.floor(yy / cell)) % 2).astype(bool)
        img[chk] = dark
        _blobs(img, rng, max(3, h * w // 6000), [accent, base], 4, 12)
    elif style == "blobs":
        _blobs(img, rng, max(8, h * w // 1500), colors, 4, 28)
    elif style == "marble":
        n = _fbm(rng, h, w, (120, 30, 8), (1, 0.5, 0.25))[..., 0]
        t = 0.5 + 0.5 * np.sin(xx * rng.uniform(0.02, 0.06) + 4 * n)
        img = base * (1 - t[..., None]) + dark * t[..., None]
    elif style == "dots":
        step = rng.uniform(16, 30)
        for y in np.arange(step / 2, h, step):
            for x in np.arange(step / 2, w, step):
                c = colors[int(rng.integers(len(colors)))]
                cv2.circle(img, (int(x + rng.normal(0, 3)), int(y + rng.normal(0, 3))), int(rng.integers(2, 8)),
                           tuple(float(v) for v in c), -1, cv2.LINE_AA)
    elif style == "text":
        img[:] = base * 0.3 + 0.7
        _text(img, rng, max(6, h * w // 2500), dark, (0.4, 1.0))
    elif style == "plaid":
        p1, p2 = rng.uniform(25, 60, 2)
        s1 = (np.sin(xx * 2 * np.pi / p1) > 0.3)
        s2 = (np.sin(yy * 2 * np.pi / p2) > 0.5)
        img[s1] = img[s1] * 0.5 + dark * 0.5
        img[s2] = img[s2] * 0.5 + accent * 0.5
    else:
        raise ValueError(style)
    img = np.ascontiguousarray(img, dtype=np.float32)
    img += 0.07 * _fbm(rng, h, w, (80, 20, 5, 2), (1, 0.6, 0.4, 0.3), ch=1)
    _blobs(img, rng, max(2, h * w // 20000), [accent, dark], 3, 10)
    _scribbles(img, rng, max(1, h * w // 40000), [dark, accent])
    _text(img, rng, max(1, h * w // 30000), dark)
    return img


STYLES = ("stripes", "checker", "blobs", "marble", "dots", "text", "plaid")


def _wall(rng, h: int, w: int, hue: float) -> np.ndarray:
    """Painted wall (rows: top of the wall first) with posters, a skirting board and marks."""
    base = _hsv(hue, rng.uniform(0.08, 0.25), rng.uniform(0.7, 0.88))
    img = np.empty((h, w, 3), np.float32)
    img[:] = base
    img += 0.05 * _fbm(rng, h, w, (200, 50, 12, 3), (1, 0.5, 0.5, 0.4), ch=1)
    img += 0.02 * _noise(rng, h, w, 90, ch=3)
    skirting = int(0.1 / TEXEL)
    img[h - skirting:] = _hsv(hue + 0.5, 0.3, 0.35) + 0.05 * _noise(rng, skirting, w, 8)
    # posters / pictures / boards
    n = max(3, int(w * TEXEL / 0.8))
    xs = np.linspace(0, w, n + 1)
    for i in range(n):
        pw = int(rng.uniform(0.3, 0.85) * (xs[i + 1] - xs[i]))
        ph = int(rng.uniform(0.3, 1.0) / TEXEL)
        x0 = int(xs[i] + rng.uniform(0.05, 0.95) * (xs[i + 1] - xs[i] - pw))
        y0 = int(rng.uniform(0.3, 1.3) / TEXEL)
        if pw < 20 or y0 + ph >= h - skirting:
            continue
        frame = int(rng.integers(3, 9))
        frame_color = _hsv(rng.random(), 0.3, rng.uniform(0.05, 0.5))
        img[max(0, y0 - frame):y0 + ph + frame, max(0, x0 - frame):x0 + pw + frame] = frame_color
        cols = _palette(rng, rng.random())
        img[y0:y0 + ph, x0:x0 + pw] = _pattern(rng, ph, pw, STYLES[int(rng.integers(len(STYLES)))], cols)
    dark = base * 0.35
    _text(img, rng, int(w * h * TEXEL * TEXEL * 1.5), dark, (0.35, 0.9))
    _blobs(img, rng, int(w * h * TEXEL * TEXEL * 3), [dark, base * 0.8], 2, 6)
    _scribbles(img, rng, int(w * h * TEXEL * TEXEL * 2), [dark])
    return img


def _floor(rng, h: int, w: int) -> np.ndarray:
    """Wooden planks along u, with grain, gaps, and a patterned rug."""
    plank = int(rng.uniform(0.12, 0.2) / TEXEL)
    hue = rng.uniform(0.05, 0.1)
    img = np.empty((h, w, 3), np.float32)
    grain = _noise(rng, h, w, 3.0)[..., 0] * 0.4 + _noise(rng, h, w, 12.0)[..., 0] * 0.6
    for y0 in range(0, h, plank):
        y1 = min(h, y0 + plank)
        img[y0:y1] = _hsv(hue + rng.uniform(-0.02, 0.02), rng.uniform(0.45, 0.7), rng.uniform(0.45, 0.7))
        # plank ends at random places
        for x in np.cumsum(rng.uniform(0.6, 1.6, 8) / TEXEL).astype(int):
            if x < w:
                img[y0:y1, x:x + 2] *= 0.5
        img[y1 - 2:y1] *= 0.45
    img *= (1 + 0.12 * grain)[..., None]
    img += 0.04 * _fbm(rng, h, w, (150, 40), (1, 0.5), ch=1)
    # a rug
    rh, rw = int(h * rng.uniform(0.25, 0.4)), int(w * rng.uniform(0.25, 0.4))
    y0, x0 = int(rng.uniform(0.05, 0.6) * h), int(rng.uniform(0.05, 0.6) * w)
    img[y0:y0 + rh, x0:x0 + rw] = _pattern(rng, rh, rw, "plaid", _palette(rng, rng.random()))
    _blobs(img, rng, int(w * h * TEXEL * TEXEL * 4), [img.mean((0, 1)) * 0.5], 2, 5)
    return img


def _ceiling(rng, h: int, w: int) -> np.ndarray:
    import cv2

    img = np.empty((h, w, 3), np.float32)
    img[:] = _hsv(rng.random(), 0.05, 0.85)
    img += 0.04 * _fbm(rng, h, w, (100, 25, 6), (1, 0.6, 0.5), ch=1)
    tile = int(0.6 / TEXEL)
    img[::tile] *= 0.7
    img[:, ::tile] *= 0.7
    for _ in range(6):
        x, y = int(rng.integers(0, w - 120)), int(rng.integers(0, h - 120))
        cv2.rectangle(img, (x, y), (x + 110, y + 110), (1.0, 1.0, 0.97), -1)
        cv2.rectangle(img, (x, y), (x + 110, y + 110), (0.4, 0.4, 0.4), 3)
    _text(img, rng, 20, np.array([0.3, 0.3, 0.3], np.float32))
    return img


def _repeated_wall(rng, noise_rng, h: int, w: int, hue: float, period: float) -> np.ndarray:
    """A wall tiled along u with one identical ``period``-metre panel (a framed poster and a skirting
    board), plus faint unique noise (from ``noise_rng``) so that only fine texture differs."""
    pw = max(8, int(round(period / TEXEL)))
    tile = np.empty((h, pw, 3), np.float32)
    tile[:] = _hsv(hue, 0.15, 0.8)
    ph, pwid = min(int(1.2 / TEXEL), h // 2), int(0.7 * pw)
    y0, x0 = min(int(1.0 / TEXEL), h // 4), (pw - pwid) // 2
    tile[max(0, y0 - 6):y0 + ph + 6, max(0, x0 - 6):x0 + pwid + 6] = _hsv(hue + 0.5, 0.3, 0.2)
    tile[y0:y0 + ph, x0:x0 + pwid] = _pattern(rng, ph, pwid, "blobs", _palette(rng, hue + 0.3))
    tile[h - int(0.1 / TEXEL):] = _hsv(hue + 0.5, 0.3, 0.35)
    img = np.tile(tile, (1, int(np.ceil(w / pw)), 1))[:, :w]
    return np.ascontiguousarray(img + 0.02 * _noise(noise_rng, h, w, 40.0), dtype=np.float32)


@dataclass
class _Texture:
    levels: list[np.ndarray]   # float32 (H, W, 3), BGR albedo; level l has texel size TEXEL·2^l

    @classmethod
    def from_image(cls, img: np.ndarray) -> "_Texture":
        import cv2

        levels = [np.ascontiguousarray(np.clip(img, 0.0, 1.0), dtype=np.float32)]
        while len(levels) < MIP_LEVELS and min(levels[-1].shape[:2]) >= 8:
            prev = levels[-1]
            levels.append(cv2.resize(prev, ((prev.shape[1] + 1) // 2, (prev.shape[0] + 1) // 2),
                                     interpolation=cv2.INTER_AREA))
        return cls(levels)

    def _bilinear(self, level: int, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        img = self.levels[level]
        h, w = img.shape[:2]
        s = TEXEL * self.levels[0].shape[1] / w   # texel size of this level (cv2.resize maps extent to extent)
        sy = TEXEL * self.levels[0].shape[0] / h
        x = np.clip(u / s - 0.5, 0, w - 1.001)
        y = np.clip(v / sy - 0.5, 0, h - 1.001)
        x0 = x.astype(np.int64)
        y0 = y.astype(np.int64)
        fx = (x - x0)[:, None].astype(np.float32)
        fy = (y - y0)[:, None].astype(np.float32)
        flat = img.reshape(-1, 3)
        i00 = y0 * w + x0
        c00, c01 = np.take(flat, i00, axis=0), np.take(flat, i00 + 1, axis=0)
        c10, c11 = np.take(flat, i00 + w, axis=0), np.take(flat, i00 + w + 1, axis=0)
        top = c00 + (c01 - c00) * fx
        bot = c10 + (c11 - c10) * fx
        return top + (bot - top) * fy

    def sample(self, u: np.ndarray, v: np.ndarray, lod: np.ndarray) -> np.ndarray:
        """Trilinear lookup at surface coordinates (metres) with level of detail ``lod`` (log2 footprint/texel)."""
        n_lv = len(self.levels)
        lod = np.clip(lod, 0.0, n_lv - 1.0)
        l0 = np.minimum(lod.astype(np.int64), n_lv - 1)
        frac = (lod - l0).astype(np.float32)
        out = np.empty((len(u), 3), np.float32)
        for lv in np.flatnonzero(np.bincount(l0, minlength=n_lv)):
            m = np.flatnonzero(l0 == lv)
            c0 = self._bilinear(int(lv), u[m], v[m])
            if lv + 1 < n_lv:
                c1 = self._bilinear(int(lv) + 1, u[m], v[m])
                c0 = c0 + (c1 - c0) * frac[m, None]
            out[m] = c0
        return out


# ------------------------------------------------------------------------------------------ geometry
# Rays are column arrays D (3, N) float32 with z_cam = 1, so a hit's ray parameter t is its z-depth.

def _rotz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _sphere_candidates(o: np.ndarray, D: np.ndarray, dn: np.ndarray, center: np.ndarray, radius: float):
    """Indices of the rays that can hit a bounding sphere (None: all of them)."""
    q = (np.asarray(center, np.float64) - o)
    qq = float(q @ q)
    if qq <= radius * radius:
        return None
    proj = (q.astype(np.float32) @ D) / dn
    ok = (proj > -radius) & (qq - proj * proj <= radius * radius * 1.001)
    return np.flatnonzero(ok)


@dataclass
class _Box:
    """Yawed box (or, with ``inside``, the room seen from within).

    Faces are numbered 2·axis + (normal sign > 0), the normal pointing towards the viewer (outwards for an
    object, inwards for the room). Surface coordinates: side faces u runs left→right seen from outside, v
    from the top edge downwards; top/bottom faces (x, y) from the corner.
    """

    center: np.ndarray
    half: np.ndarray
    yaw: float
    inside: bool
    face_tex: list[tuple[int, float, float]]   # per face: texture id, u offset, v offset (metres)
    face_label: list[int]
    name: str = ""

    def candidates(self, o, D, dn):
        return None if self.inside else _sphere_candidates(o, D, dn, self.center, float(np.linalg.norm(self.half)))

    def corners(self) -> np.ndarray | None:
        if self.inside:
            return None
        sgn = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], np.float64)
        return self.center + (sgn * self.half) @ _rotz(self.yaw).T

    def _local(self, o: np.ndarray, D: np.ndarray):
        c, s = np.float32(np.cos(self.yaw)), np.float32(np.sin(self.yaw))
        ol = _rotz(self.yaw).T @ (np.asarray(o, np.float64) - self.center)
        return ol, (c * D[0] + s * D[1], -s * D[0] + c * D[1], D[2])

    def t_hit(self, o: np.ndarray, D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ol, dl = self._local(o, D)
        with np.errstate(divide="ignore", invalid="ignore"):
            if self.inside:
                his = [np.where(d == 0, np.float32(np.inf),
                                np.where(d > 0, np.float32(h - oo), np.float32(-h - oo)) / d)
                       for d, oo, h in zip(dl, ol, self.half)]
                t = np.minimum(np.minimum(his[0], his[1]), his[2])
                axis = np.where(t == his[0], 0, np.where(t == his[1], 1, 2))
            else:
                los, his = [], []
                for d, oo, h in zip(dl, ol, self.half):
                    inv = np.float32(1.0) / d
                    ta, tb = np.float32(-h - oo) * inv, np.float32(h - oo) * inv
                    los.append(np.minimum(ta, tb))
                    his.append(np.maximum(ta, tb))
                tn = np.maximum(np.maximum(los[0], los[1]), los[2])
                tf = np.minimum(np.minimum(his[0], his[1]), his[2])
                axis = np.where(tn == los[0], 0, np.where(tn == los[1], 1, 2))
                t = np.where((tn <= tf) & (tn > EPS), tn, np.float32(np.inf))
        d_axis = np.choose(axis, dl)
        return t.astype(np.float32), (2 * axis + (d_axis < 0)).astype(np.int8)

    def surface(self, o, D, t, face):
        """(u, v) in metres (face offsets applied) and world normals (3, k) of hits on given faces."""
        ol, dl = self._local(o, D)
        px, py, pz = (np.float32(oo) + t * d for oo, d in zip(ol, dl))
        hx, hy, hz = (np.float32(h) for h in self.half)
        face = face.astype(np.int64)
        axis = face // 2
        sign = np.where(face % 2 == 1, np.float32(1), np.float32(-1))
        u = np.where(axis == 0, sign * py + hy, np.where(axis == 1, -sign * px + hx, px + hx))
        v = np.where(axis == 2, py + hy, hz - pz)
        offs = np.array([[ft[1], ft[2]] for ft in self.face_tex], np.float32)
        u, v = u + offs[face, 0], v + offs[face, 1]
        nl = np.zeros((3, len(t)), np.float32)
        nl[axis, np.arange(len(t))] = sign
        c, s = np.float32(np.cos(self.yaw)), np.float32(np.sin(self.yaw))
        n = np.stack([c * nl[0] - s * nl[1], s * nl[0] + c * nl[1], nl[2]])
        return u, v, n


@dataclass
class _Cylinder:
    """Vertical cylinder standing on the floor. Faces: 0 side, 1 top cap."""

    center: np.ndarray   # (x, y)
    radius: float
    height: float
    tex: int
    label: int
    name: str = ""

    @property
    def face_tex(self):
        return [(self.tex, 0.0, 0.0), (self.tex, 0.0, 0.0)]

    @property
    def face_label(self):
        return [self.label, self.label]

    def candidates(self, o, D, dn):
        c = np.array([self.center[0], self.center[1], self.height / 2])
        return _sphere_candidates(o, D, dn, c, float(np.hypot(self.radius, self.height / 2)))

    def corners(self) -> np.ndarray:
        sgn = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (0, 1)], np.float64)
        return np.array([self.center[0], self.center[1], 0.0]) + sgn * [self.radius, self.radius, self.height]

    def t_hit(self, o: np.ndarray, D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        f32 = np.float32
        ox, oy, oz = f32(o[0] - self.center[0]), f32(o[1] - self.center[1]), f32(o[2])
        dx, dy, dz = D
        a = dx * dx + dy * dy
        b = f32(2) * (ox * dx + oy * dy)
        c = f32(ox * ox + oy * oy - self.radius ** 2)
        disc = b * b - f32(4) * a * c
        with np.errstate(invalid="ignore", divide="ignore"):
            t1 = (-b - np.sqrt(np.maximum(disc, f32(0)))) / (f32(2) * a)
            z1 = oz + t1 * dz
            side = (disc >= 0) & (a > 1e-12) & (t1 > EPS) & (z1 >= 0) & (z1 <= self.height)
            tc = (f32(self.height) - oz) / dz
            px, py = ox + tc * dx, oy + tc * dy
            cap = (tc > EPS) & (px * px + py * py <= f32(self.radius ** 2))
        ts, tcap = np.where(side, t1, f32(np.inf)), np.where(cap, tc, f32(np.inf))
        return np.minimum(ts, tcap).astype(np.float32), (tcap < ts).astype(np.int8)

    def surface(self, o, D, t, face):
        f32 = np.float32
        px = f32(o[0] - self.center[0]) + t * D[0]
        py = f32(o[1] - self.center[1]) + t * D[1]
        pz = f32(o[2]) + t * D[2]
        r, cap = f32(self.radius), face == 1
        ang = np.arctan2(py, px)
        u = np.where(cap, px + r + f32(2 * np.pi) * r, (ang + f32(np.pi)) * r)
        v = np.where(cap, py + r, f32(self.height) - pz)
        n = np.stack([np.where(cap, 0, px / r), np.where(cap, 0, py / r), cap.astype(np.float32)])
        return u, v, n.astype(np.float32)


@dataclass
class SyntheticScene:
    """The scene model: primitives, textures, lights. Built deterministically by :func:`build_scene`."""

    room: tuple[float, float, float]
    prims: list = field(default_factory=list)
    textures: list[_Texture] = field(default_factory=list)
    lights: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    labels: dict[int, str] = field(default_factory=dict)
    _grids: dict = field(default_factory=dict, repr=False)

    def intersect(self, origin: np.ndarray, D: np.ndarray,
                  candidates: dict[int, np.ndarray] | None = None) -> dict[str, np.ndarray]:
        """Nearest hits along ``origin + t·D`` for rays D (3, N): t, face, prim, u, v, normal (3, N), label, texture.

        ``candidates`` optionally gives, per primitive index, the only rays that may hit it (culling).
        """
        o = np.asarray(origin, dtype=np.float64)
        D = np.ascontiguousarray(D, dtype=np.float32)
        n = D.shape[1]
        dn = np.sqrt((D * D).sum(0))
        best = np.full(n, np.inf, np.float32)
        face = np.zeros(n, np.int8)
        which = np.full(n, -1, np.int64)
        for i, prim in enumerate(self.prims):
            idx = candidates[i] if candidates is not None and i in candidates else prim.candidates(o, D, dn)
            if idx is None:
                t, f = prim.t_hit(o, D)
                closer = np.flatnonzero(t < best)
                sel = closer
            else:
                if len(idx) == 0:
                    continue
                t, f = prim.t_hit(o, D[:, idx])
                closer = np.flatnonzero(t < best[idx])
                sel = idx[closer]
            best[sel], face[sel], which[sel] = t[closer], f[closer], i
        if np.any(which < 0):
            raise RuntimeError("synthetic ray cast: a ray left the room (camera outside the room?)")
        out = {"t": best, "face": face, "prim": which, "label": np.zeros(n, np.int64),
               "texture": np.zeros(n, np.int64), "u": np.zeros(n, np.float32), "v": np.zeros(n, np.float32),
               "normal": np.zeros((3, n), np.float32)}
        for i in np.flatnonzero(np.bincount(which, minlength=len(self.prims))):
            prim = self.prims[int(i)]
            m = np.flatnonzero(which == i)
            fm = face[m].astype(np.int64)
            u, v, nrm = prim.surface(o, D[:, m], best[m], fm)
            out["texture"][m] = np.array([ft[0] for ft in prim.face_tex])[fm]
            out["label"][m] = np.array(prim.face_label)[fm]
            out["u"][m], out["v"][m], out["normal"][:, m] = u, v, nrm
        return out

    def _rays(self, camera: Camera, cam_from_world: Pose, pixels: np.ndarray | None) -> np.ndarray:
        if pixels is None:  # full image, cached per camera
            key = (camera.model, camera.width, camera.height, camera.params)
            if key not in self._grids:
                yy, xx = np.mgrid[0:camera.height, 0:camera.width]
                xy = camera.unproject(np.stack([xx.ravel(), yy.ravel()], 1).astype(np.float64))
                self._grids[key] = np.concatenate([xy, np.ones((len(xy), 1))], axis=1).T.astype(np.float32)
            rays_cam = self._grids[key]
        else:
            xy = camera.unproject(np.asarray(pixels, np.float64).reshape(-1, 2))
            rays_cam = np.concatenate([xy, np.ones((len(xy), 1))], axis=1).T.astype(np.float32)
        return cam_from_world.R.T.astype(np.float32) @ rays_cam   # z_cam = 1: t is the z-depth

    def _screen_culling(self, camera: Camera, cam_from_world: Pose) -> dict[int, np.ndarray]:
        """Per primitive, the pixels (flat indices) inside its projected bounding box, when it is in front."""
        out: dict[int, np.ndarray] = {}
        w, h = camera.width, camera.height
        for i, prim in enumerate(self.prims):
            corners = prim.corners()
            if corners is None:
                continue
            pc = cam_from_world.transform(corners)
            if np.all(pc[:, 2] <= 0):
                out[i] = np.zeros(0, np.int64)
            elif np.all(pc[:, 2] > 1e-3) and not camera.has_distortion:
                uv = camera.project(pc)
                c0, r0 = np.floor(uv.min(0)).astype(int) - 1
                c1, r1 = np.ceil(uv.max(0)).astype(int) + 2
                c0, r0, c1, r1 = max(c0, 0), max(r0, 0), min(c1, w), min(r1, h)
                if c0 >= c1 or r0 >= r1:
                    out[i] = np.zeros(0, np.int64)
                else:
                    out[i] = (np.arange(r0, r1)[:, None] * w + np.arange(c0, c1)[None]).ravel()
        return out

    def raycast(self, camera: Camera, cam_from_world: Pose, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (N, 3) and z-depths (N,) seen at ``pixels`` (N, 2, OpenCV convention)."""
        D = self._rays(camera, cam_from_world, pixels)
        t = self.intersect(cam_from_world.center, D)["t"].astype(np.float64)
        return cam_from_world.center + (t * D.astype(np.float64)).T, t

    def render(self, camera: Camera, cam_from_world: Pose, rng: np.random.Generator | None = None,
               noise_std: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """BGR uint8 image, float32 z-depth (metres) and uint8 label map of one view."""
        w, h = camera.width, camera.height
        D = self._rays(camera, cam_from_world, None)
        o = cam_from_world.center
        hit = self.intersect(o, D, self._screen_culling(camera, cam_from_world))
        t, nrm = hit["t"], hit["normal"]
        dn = np.sqrt((D * D).sum(0))
        cos = np.abs((nrm * D).sum(0)) / dn
        f = float(np.sqrt(camera.K[0, 0] * camera.K[1, 1]))
        footprint = t * dn / (np.float32(f * TEXEL) * np.sqrt(np.maximum(cos, np.float32(0.05))))
        lod = np.log2(np.maximum(footprint, np.float32(1e-6)))
        albedo = np.empty((len(t), 3), np.float32)
        for k in np.flatnonzero(np.bincount(hit["texture"], minlength=len(self.textures))):
            m = np.flatnonzero(hit["texture"] == k)
            albedo[m] = self.textures[int(k)].sample(hit["u"][m], hit["v"][m], lod[m])
        P = o.astype(np.float32)[:, None] + t * D
        shade = np.full(len(t), 0.35, np.float32)
        for light in self.lights:
            lv = light.astype(np.float32)[:, None] - P
            ln2 = (lv * lv).sum(0)
            ln = np.sqrt(ln2)
            shade += np.float32(0.45) * np.maximum((nrm * lv).sum(0) / ln, 0) / (1 + np.float32(0.02) * ln2)
        img = albedo * (shade * np.float32(255.0))[:, None]
        if rng is not None and noise_std > 0:
            img += rng.standard_normal(img.shape, dtype=np.float32) * np.float32(noise_std)
        bgr = np.clip(np.rint(img), 0, 255).astype(np.uint8).reshape(h, w, 3)
        return bgr, t.reshape(h, w).astype(np.float32), hit["label"].reshape(h, w).astype(np.uint8)


# ----------------------------------------------------------------------------------------- building

def _look_at(center: np.ndarray, forward: np.ndarray, roll: float = 0.0) -> Pose:
    f = forward / np.linalg.norm(forward)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    dn = np.cross(f, r)
    c, s = np.cos(roll), np.sin(roll)
    r, dn = c * r + s * dn, -s * r + c * dn
    world_from_cam = np.stack([r, dn, f], axis=1)
    R = world_from_cam.T
    return Pose(R, -R @ center)


def trajectories(config: SyntheticConfig, density: int | None = None) -> tuple[list[Pose], list[Pose]]:
    """Mapping loop (dense) and test loop (smaller radius, other heights, in-between angles) with
    ``n_test · density`` frames (``density``: ``config.test_density`` by default)."""
    d = config.test_density if density is None else int(density)
    rng = np.random.default_rng([config.seed, 1])
    lx, ly, _ = config.room
    c0 = np.array([lx / 2, ly / 2])
    a, b = 0.22 * lx, 0.2 * ly
    ph = rng.uniform(0, 2 * np.pi, 4)

    def loop(n, scale, shift, height, yaw_amp, pitch0, k):
        poses = []
        for i in range(n):
            th = 2 * np.pi * (i + shift) / max(n, 1) + ph[0]
            pos = np.array([c0[0] + scale * a * np.cos(th), c0[1] + scale * b * np.sin(th),
                            height(th)])
            yaw = th + yaw_amp * np.sin(k * th + ph[1]) + 0.1 * np.cos(th + ph[2])
            pitch = pitch0 + 0.1 * np.sin(2 * th + ph[3])
            fwd = np.array([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)])
            poses.append(_look_at(pos, fwd, roll=0.05 * np.sin(5 * th)))
        return poses

    mapping = loop(config.n_map, 1.0, 0.0, lambda th: 1.45 + 0.1 * np.sin(2 * th), 0.2, -0.36, 2)
    test = loop(config.n_test * d, 0.7, 0.5 * d, lambda th: 1.35 + 0.2 * np.sin(3 * th + 1), 0.25, -0.3, 1)
    return mapping, test


def build_scene(config: SyntheticConfig = SyntheticConfig()) -> SyntheticScene:
    """Room, objects and textures for ``config.seed`` (deterministic)."""
    rng = np.random.default_rng([config.seed, 0])
    lx, ly, lz = config.room
    scene = SyntheticScene(room=config.room)
    wall_hue = rng.random()
    # --- room: faces 0/1 x=0 / x=lx walls, 2/3 y walls, 4 floor, 5 ceiling (texture per face)
    tex_ids = []
    names = ["wall x=0", f"wall x={lx:g}", "wall y=0", f"wall y={ly:g}", "floor", "ceiling"]
    dims = [(ly, lz), (ly, lz), (lx, lz), (lx, lz), (lx, ly), (lx, ly)]
    for i, (du, dv) in enumerate(dims):
        h, w = int(np.ceil(dv / TEXEL)), int(np.ceil(du / TEXEL))
        if config.repeated and i < 4:   # the same poster rng for every wall: identical panels everywhere
            img = _repeated_wall(np.random.default_rng([config.seed, 7]), np.random.default_rng([config.seed, 8, i]),
                                 h, w, wall_hue, config.repeat_period)
        elif i < 4:
            img = _wall(rng, h, w, wall_hue + 0.08 * (i - 1.5))
        elif i == 4:
            img = _floor(rng, h, w)
        else:
            img = _ceiling(rng, h, w)
        scene.textures.append(_Texture.from_image(img))
        tex_ids.append(len(scene.textures) - 1)
    # room faces are ordered 2·axis + (inward normal sign > 0): x=0 wall has normal +x → face 1
    order = [1, 0, 3, 2, 5, 4]  # face index → room-face name index (face 0: normal −x → wall x=lx)
    room = _Box(np.array([lx / 2, ly / 2, lz / 2]), np.array([lx / 2, ly / 2, lz / 2]), 0.0, True,
                [(tex_ids[order[f]], 0.0, 0.0) for f in range(6)], [order[f] + 1 for f in range(6)], "room")
    scene.prims.append(room)
    scene.labels.update({i + 1: n for i, n in enumerate(names)})
    # --- objects, kept clear of both camera paths
    mapping, test = trajectories(config, density=1)      # the same room whatever the test density
    cams = np.array([p.center[:2] for p in mapping + test])
    n_obj = config.n_boxes + config.n_cylinders
    hues = (rng.random() + np.arange(n_obj) / n_obj) % 1.0
    rng.shuffle(hues)
    styles = [STYLES[i % len(STYLES)] for i in rng.permutation(max(n_obj, len(STYLES)))][:n_obj]
    placed: list[tuple[np.ndarray, float]] = []
    for k in range(n_obj):
        is_box = k < config.n_boxes
        for _ in range(500):
            if is_box:
                half = np.array([rng.uniform(0.15, 0.5), rng.uniform(0.15, 0.5), rng.uniform(0.15, 0.7)])
                rad = float(np.hypot(half[0], half[1]))
            else:
                half = np.array([rng.uniform(0.12, 0.3), 0, rng.uniform(0.3, 0.8)])
                rad = float(half[0])
            xy = rng.uniform([rad + 0.05, rad + 0.05], [lx - rad - 0.05, ly - rad - 0.05])
            if len(cams) and np.min(np.linalg.norm(cams - xy, axis=1)) < rad + 0.5:
                continue
            if any(np.linalg.norm(xy - q) < rad + r + 0.1 for q, r in placed):
                continue
            break
        else:
            raise RuntimeError("synthetic scene: could not place all objects; use fewer or a larger room")
        placed.append((xy, rad))
        label = 7 + k
        style = styles[k]
        cols = _palette(rng, hues[k])
        if is_box:
            wx, wy, wz = 2 * half
            widths = [wy, wy, wx, wx, wx, wx]           # face u-extent, faces ordered 2·axis + sign
            heights = [wz, wz, wz, wz, wy, wy]
            offs = np.concatenate([[0.0], np.cumsum(widths)[:-1]]) + 0.02 * np.arange(6)
            W = int(np.ceil((offs[-1] + widths[-1] + 0.02) / TEXEL))
            H = int(np.ceil((max(heights) + 0.02) / TEXEL))
            scene.textures.append(_Texture.from_image(_pattern(rng, H, W, style, cols)))
            tid = len(scene.textures) - 1
            yaw = float(rng.uniform(0, np.pi / 2))
            name = f"box {k} ({style})"
            scene.prims.append(_Box(np.array([xy[0], xy[1], half[2]]), half, yaw, False,
                                    [(tid, float(o), 0.0) for o in offs], [label] * 6, name))
        else:
            r, hgt = float(half[0]), float(2 * half[2])
            W = int(np.ceil((2 * np.pi * r + 2 * r + 0.02) / TEXEL))
            H = int(np.ceil((max(hgt, 2 * r) + 0.02) / TEXEL))
            scene.textures.append(_Texture.from_image(_pattern(rng, H, W, style, cols)))
            name = f"cylinder {k} ({style})"
            scene.prims.append(_Cylinder(xy.copy(), r, hgt, len(scene.textures) - 1, label, name))
        scene.labels[label] = name
    scene.lights = np.array([[0.3 * lx, 0.35 * ly, lz - 0.15], [0.7 * lx, 0.65 * ly, lz - 0.15]])
    return scene


# ---------------------------------------------------------------------------------------- writing

def _write_png(path: Path, img: np.ndarray) -> None:
    import cv2

    if not cv2.imwrite(str(path), img, [cv2.IMWRITE_PNG_COMPRESSION, 1]):
        raise DatasetError(f"cannot write {path}")


def generate_scene(root: Path, config: SyntheticConfig = SyntheticConfig()) -> Path:
    """Write the synthetic scene of ``config`` in 7-Scenes layout under ``root`` (created); returns ``root``."""
    from tqdm import tqdm

    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    log.info("generating synthetic scene (seed %d, %d mapping + %d test frames) in %s",
             config.seed, config.n_map, config.n_test, root)
    scene = build_scene(config)
    mapping, test = trajectories(config)
    camera = config.camera
    write_intrinsics_file(root / "intrinsics.txt", camera)
    (root / "TrainSplit.txt").write_text("sequence1\n")
    (root / "TestSplit.txt").write_text("sequence2\n")
    objects = [{"label": lab, "name": nm} for lab, nm in sorted(scene.labels.items())]
    (root / "scene.json").write_text(json.dumps({"room": list(config.room), "labels": objects}, indent=1))
    jobs = [(1, i, p) for i, p in enumerate(mapping)] + [(2, i, p) for i, p in enumerate(test)]
    for seq in sorted({j[0] for j in jobs}):
        (root / f"seq-{seq:02d}").mkdir(exist_ok=True)
    for seq, i, pose in tqdm(jobs, desc="synthetic scene", unit="frame"):
        rng = np.random.default_rng([config.seed, 2, seq, i])
        bgr, depth, label = scene.render(camera, pose, rng, config.noise_std)
        stem = root / f"seq-{seq:02d}" / f"frame-{i:06d}"
        mm = np.rint(depth * 1000.0)
        depth_u16 = np.where((mm > 0) & (mm < 65535), mm, 0).astype(np.uint16)
        _write_png(stem.with_name(stem.name + ".color.png"), bgr)
        _write_png(stem.with_name(stem.name + ".depth.png"), depth_u16)
        _write_png(stem.with_name(stem.name + ".label.png"), label)
        write_pose_file(stem.with_name(stem.name + ".pose.txt"), pose)
    (root / "synthetic.json").write_text(config.to_json() + "\n")
    return root


def label_path(image: PosedImage) -> Path | None:
    """The synthetic frame's ``.label.png`` (uint8 labels, names in ``scene.json``), if there is one."""
    if image.image_path is None:
        return None
    p = image.image_path.with_name(image.image_path.name.replace(".color.png", ".label.png"))
    return p if p.is_file() and p != image.image_path else None


# ------------------------------------------------------------------------------------------ caching

DONE_MARKER = ".done"


def cache_dir() -> Path:
    return Path(os.environ.get("SEMCOND_CACHE") or Path.home() / ".cache" / "semcond") / "synthetic"


def _is_complete(root: Path, config: SyntheticConfig) -> bool:
    marker = root / DONE_MARKER
    return marker.is_file() and marker.read_text().strip() == config.to_json()


def ensure_synthetic(name: str, config: SyntheticConfig | None = None, cache: Path | None = None) -> Path:
    """Path of the cached scene ``name``, generated first (atomically) when missing or stale."""
    if not _NAME_RE.match(name):
        raise DatasetError(f"synthetic scene name {name!r} must be letters, digits, '.', '_' or '-' "
                           "(e.g. synthetic:demo, synthetic:small)")
    config = config or config_for_name(name)
    base = Path(cache) if cache is not None else cache_dir()
    final = base / name
    if _is_complete(final, config):
        return final
    base.mkdir(parents=True, exist_ok=True)
    tmp = base / f".{name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    try:
        generate_scene(tmp, config)
        (tmp / DONE_MARKER).write_text(config.to_json() + "\n")
        if final.exists():
            if _is_complete(final, config):      # another process finished first
                shutil.rmtree(tmp, ignore_errors=True)
                return final
            log.info("synthetic scene %s was generated with another config; regenerating", final)
            stale = base / f".{name}.stale-{uuid.uuid4().hex[:8]}"
            os.rename(final, stale)
            shutil.rmtree(stale, ignore_errors=True)
        try:
            os.rename(tmp, final)
        except OSError:
            if not _is_complete(final, config):
                raise
            shutil.rmtree(tmp, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


def load_synthetic(path: str, frames: str = "all", cache: Path | None = None) -> Dataset:
    """``synthetic:NAME`` loader: the cached scene (generated when needed) through the 7-Scenes loader."""
    root = ensure_synthetic(str(path), cache=cache)
    return load_7scenes(root, frames, kind="synthetic")
