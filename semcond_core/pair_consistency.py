"""Does the reconstruction agree with the pairs it was built from? A post-SfM check of the view graph.

Incremental SfM can converge to a wrong reconstruction that still has a small reprojection error: views
of a symmetric or repetitive scene from different places (doppelgängers) verify as pairs, and the
reconstruction folds to fit some of them. Every verified pair said "these matches fit one relative pose";
a reconstruction that is right gives (almost) every such pair that relative pose back, and a folded one
cannot satisfy the pairs on both sides of the fold. So for each verified pair whose two images are
registered, the pair's *inlier* matches are scored by their Sampson distance under the reconstruction's
relative pose and refined cameras; the pair is **contradicted** when fewer than ``agree_fraction`` of
them lie within ``max_error`` px (a cheap check: one Sampson distance per verified inlier, no RANSAC, no
ground truth).

:func:`refine_view_graph` uses it twice. As a **filter**: the contradicted pairs are dropped from the
database and SfM is re-run without them (at most ``max_rounds`` times, until no pair is contradicted);
on the scenes with a trustworthy ground truth every pair it dropped was false by the ground-truth
epipolar geometry (fountain-P11 5/5, Herz-Jesus-P25 8/8, nerf-bird 1/1), and on the same databases the maps
did not get worse (centre error median 0.29 → 0.23 %, 0.43 → 0.40 %, 3.29 → 2.98 % of the trajectory radius).
As **evidence**: the fraction of the verified pairs the first reconstruction contradicted (and the one the
kept reconstruction still contradicts) is recorded in ``map.yaml`` (``consistency``); above
``warn_fraction`` the build warns that the map may be wrong (correct maps here: 0-9 %; the wrong
nerf-beer and statue-of-liberty maps: 43-49 % and 28-73 % over three runs).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Callable, Mapping, Sequence

import numpy as np

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ConsistencyConfig:
    """``max_error``: Sampson distance (px) an inlier must keep under the reconstruction (the RANSAC
    threshold of verification); ``agree_fraction``: inliers that must keep it for the pair to agree;
    ``warn_fraction``: contradicted pairs above which the build warns that the map may be wrong."""

    enabled: bool = True
    max_error: float = 4.0
    agree_fraction: float = 0.5
    warn_fraction: float = 0.25
    max_rounds: int = 2            # SfM re-runs without the contradicted pairs (0: check only)


@dataclass(frozen=True)
class PairAgreement:
    """One verified pair (dataset image indices) and the fraction of its inliers the reconstruction keeps."""

    i: int
    j: int
    num_inliers: int
    agree_fraction: float


@dataclass(frozen=True)
class ConsistencyReport:
    """How many verified pairs with both images registered the reconstruction contradicts."""

    num_checked: int
    num_contradicted: int
    num_unregistered: int          # verified pairs with an image the reconstruction did not register
    warn_fraction: float
    contradicted: tuple[tuple[int, int], ...] = field(default=())

    @property
    def contradicted_fraction(self) -> float:
        return self.num_contradicted / self.num_checked if self.num_checked else 0.0

    @property
    def suspicious(self) -> bool:
        return self.contradicted_fraction > self.warn_fraction

    def to_dict(self, names: Sequence[str] | None = None) -> dict:
        pairs = [[names[i], names[j]] if names is not None else [int(i), int(j)] for i, j in self.contradicted]
        return {"pairs_checked": self.num_checked, "pairs_contradicted": self.num_contradicted,
                "contradicted_fraction": round(self.contradicted_fraction, 4),
                "pairs_unregistered": self.num_unregistered, "warn_fraction": self.warn_fraction,
                "agrees": not self.suspicious, "contradicted": pairs}


def pair_agreements(rec, keypoints: Sequence[np.ndarray], inliers: Mapping[tuple[int, int], np.ndarray],
                    image_ids: Sequence[int], config: ConsistencyConfig = ConsistencyConfig()
                    ) -> tuple[list[PairAgreement], int]:
    """Agreement of every pair ``(i, j)`` → inlier matches (M×2 indices into ``keypoints[i]``/``[j]``, OpenCV
    pixel convention) whose two images ``image_ids[i]``/``[j]`` are registered in ``rec``; and how many
    pairs had an unregistered image."""
    from .colmap_glue import camera_from_pycolmap, pose_from_rigid3d

    cams, poses = {}, {}
    for iid, im in rec.images.items():
        if im.has_pose:
            cfw = im.cam_from_world() if callable(im.cam_from_world) else im.cam_from_world
            poses[int(iid)] = pose_from_rigid3d(cfw)
            cams[int(iid)] = camera_from_pycolmap(rec.cameras[im.camera_id])
    out, skipped = [], 0
    for (i, j), m in inliers.items():
        a, b = int(image_ids[i]), int(image_ids[j])
        mm = np.asarray(m, np.int64).reshape(-1, 2)
        if a not in poses or b not in poses:
            skipped += 1
            continue
        if len(mm) == 0:
            continue
        frac = agree_fraction(keypoints[i], keypoints[j], mm, cams[a], cams[b], poses[a], poses[b], config.max_error)
        out.append(PairAgreement(int(i), int(j), len(mm), frac))
    return out, skipped


def agree_fraction(kp0, kp1, mm: np.ndarray, cam0, cam1, pose0, pose1, max_error: float) -> float:
    """Fraction of the matches ``mm`` (M×2) within ``max_error`` px Sampson distance under two posed cameras."""
    from .mapping import sampson_error_px

    err = sampson_error_px(np.asarray(kp0)[mm[:, 0]], np.asarray(kp1)[mm[:, 1]], cam0, cam1, pose0, pose1)
    return float(np.mean(np.nan_to_num(err, nan=np.inf) < max_error))


def check_reconstruction(rec, keypoints: Sequence[np.ndarray], inliers: Mapping[tuple[int, int], np.ndarray],
                         image_ids: Sequence[int], config: ConsistencyConfig = ConsistencyConfig()
                         ) -> ConsistencyReport:
    """:class:`ConsistencyReport` of ``rec`` against its verified pairs (see :func:`pair_agreements`)."""
    agreements, skipped = pair_agreements(rec, keypoints, inliers, image_ids, config)
    bad = tuple((a.i, a.j) for a in agreements if a.agree_fraction < config.agree_fraction)
    return ConsistencyReport(len(agreements), len(bad), skipped, config.warn_fraction, bad)


@dataclass(frozen=True)
class ViewGraphResult:
    """The reconstruction :func:`refine_view_graph` kept, the check of the first one (the evidence), the
    check of the kept one against the pairs it was built from, and the pairs dropped (dataset indices)."""

    reconstruction: object
    first: ConsistencyReport
    final: ConsistencyReport
    dropped: tuple[tuple[int, int], ...]
    rounds: int

    @property
    def suspicious(self) -> bool:
        """The first reconstruction contradicted too many pairs, or the kept one still does."""
        return self.first.suspicious or self.final.suspicious

    def to_dict(self, names: Sequence[str] | None = None) -> dict:
        def pairs(ps):
            return [[names[i], names[j]] if names is not None else [int(i), int(j)] for i, j in ps]

        first = self.first.to_dict(names)
        first.pop("contradicted")
        return {**first, "agrees": not self.suspicious, "rounds": self.rounds, "pairs_dropped": pairs(self.dropped),
                "final_pairs_checked": self.final.num_checked, "final_pairs_contradicted": self.final.num_contradicted,
                "final_contradicted_fraction": round(self.final.contradicted_fraction, 4)}


def refine_view_graph(rec, keypoints: Sequence[np.ndarray], inliers: Mapping[tuple[int, int], np.ndarray],
                      image_ids: Sequence[int], drop_and_rebuild: Callable[[Sequence[tuple[int, int]]], object],
                      config: ConsistencyConfig = ConsistencyConfig()) -> ViewGraphResult:
    """Check ``rec`` against its verified pairs; while it contradicts some (and rounds are left), call
    ``drop_and_rebuild(pairs)`` (remove those pairs' geometry from the database, re-run SfM, return the new
    reconstruction or None) and check again. A first reconstruction that was not suspicious is kept when a
    rebuild registers fewer images (a dropped pair may have been an image's only link)."""
    remaining = dict(inliers)
    first = report = check_reconstruction(rec, keypoints, remaining, image_ids, config)
    kept, dropped, rounds = rec, [], 0
    while report.contradicted and rounds < config.max_rounds:
        rounds += 1
        for p in report.contradicted:
            remaining.pop(p, None)
        dropped.extend(report.contradicted)
        log.info("view graph: the reconstruction contradicts %d of %d verified pairs; SfM again without them "
                 "(round %d)", report.num_contradicted, report.num_checked, rounds)
        new = drop_and_rebuild(report.contradicted)
        if new is None:
            break
        if not first.suspicious and new.num_reg_images() < rec.num_reg_images():
            log.info("view graph: the rebuild registers %d < %d images: keeping the first reconstruction",
                     new.num_reg_images(), rec.num_reg_images())
            kept = rec
            report = check_reconstruction(rec, keypoints, remaining, image_ids, config)
            break
        kept = new
        report = check_reconstruction(new, keypoints, remaining, image_ids, config)
    return ViewGraphResult(kept, first, report, tuple(dropped), rounds)


def describe_consistency(record: Mapping) -> str:
    """One line for ``map build`` from the ``map.yaml`` ``consistency`` record (an SfM reconstruction against its
    verified pairs, or known poses against the pairs that verify without them: :mod:`.known_pose_check`)."""
    n, bad = int(record["pairs_checked"]), int(record["pairs_contradicted"])
    if record.get("checked") == "known_poses":
        line = (f"pose check: the known poses contradicted {bad}/{n} pairs that verify without them "
                f"({100 * float(record['contradicted_fraction']):.1f} %)")
        if not record.get("agrees", True):
            line += (f" -- above {100 * float(record['warn_fraction']):.0f} %: THE POSES DISAGREE WITH THE IMAGES, or "
                     "the scene repeats so that most matches go to a copy (check the poses' clock, --pose-time-offset, "
                     "the camera mount, --body-from-camera, and the calibration)")
        return line
    line = (f"view graph: the reconstruction contradicted {bad}/{n} verified pairs "
            f"({100 * float(record['contradicted_fraction']):.1f} %)")
    if record.get("rounds"):
        line += (f"; SfM re-run {record['rounds']}x without them: {record['final_pairs_contradicted']}"
                 f"/{record.get('final_pairs_checked', '?')} contradicted after")
    if not record.get("agrees", True):
        line += f" -- above {100 * float(record['warn_fraction']):.0f} %: THE MAP MAY BE WRONG (symmetric or repetitive scene?)"
    return line
