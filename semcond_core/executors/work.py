"""The work itself, the same code whichever executor runs it: extract one image, match + verify one
chunk of pairs. :class:`MapWorker` holds a method built once; the Ray executor runs it as an actor,
the local executor calls these functions in-process with the driver's method."""
from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from typing import Mapping, Sequence

from ..errors import DatasetError, SemcondError
from ..types import Camera, Features, Pose
from .base import ExtractionResult, PairChunk, PairResult

log = logging.getLogger(__name__)


def extract_image(method, image) -> ExtractionResult:
    """Features of one ``PosedImage`` (with the tiny-image global descriptor when the method has none);
    a bad image (unreadable, wrong size) is an :class:`ExtractionResult` with ``error``, not an exception."""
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
    return ExtractionResult(image.name, feats)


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

    def extract(self, images: Sequence) -> list[ExtractionResult]:
        return [extract_image(self.method, im) for im in images]

    def match(self, chunk: PairChunk, context: VerifyContext, *features: Features) -> list[PairResult]:
        return match_chunk(self.method, chunk, dict(zip(chunk.images, features)), context)
