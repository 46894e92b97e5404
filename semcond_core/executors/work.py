"""The work itself, the same code whichever executor runs it: extract one image, match + verify one
chunk of pairs. :class:`MapWorker` holds a method built once; the Ray executor runs it as an actor,
the local executor calls these functions in-process with the driver's method."""
from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from ..errors import DatasetError, SemcondError
from ..types import Camera, Features, Pose
from .base import ExtractionResult, PairChunk, PairResult

log = logging.getLogger(__name__)


def storage_form(f: Features) -> Features:
    """``f`` as ``features.h5`` stores it (float16 descriptors, float32 keypoints / scores / global
    descriptor): done by the worker, so the driver's write converts nothing and half the bytes travel."""
    from ..mapbundle import as_rows

    n = len(f)
    glob = None if f.global_descriptor is None else np.asarray(f.global_descriptor, np.float32).ravel()
    return Features(np.asarray(f.keypoints, np.float32).reshape(n, 2), np.asarray(f.scores, np.float32).reshape(n),
                    as_rows(f.desc_texture, np.float16, n), as_rows(f.desc_semantic, np.float16, n),
                    tuple(int(v) for v in f.image_size), glob)


def compute_form(f: Features) -> Features:
    """Stored features as :meth:`~semcond_core.mapbundle.FeatureStore.get` returns them (float32 descriptors):
    what matching uses on every executor, so a chunk matched from the object store equals one matched from
    ``features.h5``."""
    if f.desc_texture.dtype == np.float32 and f.desc_semantic.dtype == np.float32:
        return f
    return Features(f.keypoints, f.scores, f.desc_texture.astype(np.float32), f.desc_semantic.astype(np.float32),
                    f.image_size, f.global_descriptor)


def extract_image(method, image) -> ExtractionResult:
    """Features of one ``PosedImage`` in :func:`storage_form` (with the tiny-image global descriptor when the
    method has none); a bad image (unreadable, wrong size) is an :class:`ExtractionResult` with ``error``,
    not an exception."""
    from ..retrieval import tiny_image_descriptor

    try:
        img = image.load_image()
        h, w = img.shape[:2]
        if (w, h) != (image.camera.width, image.camera.height):
            raise DatasetError(f"image {image.name} is {w}x{h} but its camera is {image.camera.width}x"
                               f"{image.camera.height}; fix the dataset's intrinsics")
        feats = method.extract(img)
    except SemcondError as err:
        return ExtractionResult(image.name, None, str(err))
    if feats.global_descriptor is None:
        feats = Features(feats.keypoints, feats.scores, feats.desc_texture, feats.desc_semantic,
                         feats.image_size, tiny_image_descriptor(img))
    return ExtractionResult(image.name, storage_form(feats))


@dataclass(frozen=True)
class VerifyContext:
    """What two-view verification needs about the images of a chunk (indexed by dataset index)."""

    known_poses: bool
    cameras: Mapping[int, Camera]
    poses: Mapping[int, Pose | None]
    config: object  # MapBuildConfig (thresholds)
    focal_priors: Mapping[int, bool] | None = None   # focal length trusted (default: yes)
    camera_ids: Mapping[int, int] | None = None      # shared camera ids (default: one per image of a pair)
    min_inlier_ratio: float | None = None            # default: config.min_inlier_ratio

    def subset(self, indices: Sequence[int]) -> "VerifyContext":
        def part(d):
            return None if d is None else {i: d[i] for i in indices}

        return VerifyContext(self.known_poses, part(self.cameras), part(self.poses), self.config,
                             part(self.focal_priors), part(self.camera_ids), self.min_inlier_ratio)

    def pair_options(self, i: int, j: int) -> dict:
        """The per-pair keyword arguments of :func:`semcond_core.mapping.verify_pair`."""
        fp, ids = self.focal_priors, self.camera_ids
        return {"focal_priors": (True, True) if fp is None else (fp[i], fp[j]),
                "camera_ids": (1, 2) if ids is None else (ids[i], ids[j]),
                "min_inlier_ratio": self.min_inlier_ratio}


def match_chunk(method, chunk: PairChunk, feats: Mapping[int, Features], context: VerifyContext) -> list[PairResult]:
    """One-vs-many matching of every first image of the chunk against its partners, then verification."""
    from ..mapping import verify_pair

    by_first: dict[int, list[int]] = {}
    for i, j in chunk.pairs:
        by_first.setdefault(i, []).append(j)
    out: list[PairResult] = []
    for i, js in by_first.items():
        for j, m in zip(js, method.match_many(feats[i], [feats[j] for j in js])):
            geom = verify_pair(m, feats[i].keypoints, feats[j].keypoints, context.cameras[i], context.cameras[j],
                               context.poses[i], context.poses[j], context.known_poses, context.config,
                               **context.pair_options(i, j))
            out.append(PairResult(i, j, m, geom))
    return out


class MapWorker:
    """A method loaded once, serving extraction batches and matching chunks (a Ray actor's body)."""

    def __init__(self, settings: dict, device: str = "cpu", precision: str = "fp32", threads: int = 1) -> None:
        import torch

        from ..mapbundle import MethodSettings

        if threads > 0:
            torch.set_num_threads(int(threads))
        self.method = MethodSettings.from_dict(settings).build(device=device, precision=precision)

    def pid(self) -> int:
        return os.getpid()

    def extract(self, images: Sequence) -> ExtractionResult | tuple[ExtractionResult, ...]:
        """One result per image: called with ``num_returns=len(images)``, so that each image's features are
        an object of their own in the object store (the matching tasks take them from there)."""
        out = tuple(extract_image(self.method, im) for im in images)
        return out[0] if len(out) == 1 else out

    def match(self, chunk: PairChunk, context: VerifyContext, *features: Features | ExtractionResult) -> list[PairResult]:
        """``features``: one per image of the chunk, as features or as the extraction result holding them."""
        feats = [compute_form(f.features if isinstance(f, ExtractionResult) else f) for f in features]
        return match_chunk(self.method, chunk, dict(zip(chunk.images, feats)), context)
