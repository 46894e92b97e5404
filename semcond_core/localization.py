"""Localize a query image against a map bundle: retrieval → matching → 2D–3D → PnP + covariance.

:class:`Localizer` does one query at a time and never substitutes anything for a failed
localization: a failure is ``LocalizationResult(success=False, pose=None, reason=...)``.
``extract`` and ``localize_features`` are separate so a caller (the ROS node) can cache features.

Covariance (``LocalizationResult.covariance``): 6×6 in ROS ``PoseWithCovariance`` order
(x, y, z, rot_x, rot_y, rot_z) of ``world_from_camera`` in the map frame — the camera centre and a
rotation perturbation about the fixed map axes, ``R_wc' = Exp(δθ) R_wc``. With
``covariance="jacobian"`` (default) it comes from the Jacobian of the inliers' reprojection
residuals at the solution, scaled by the residual variance (see :func:`pose_covariance`; it
accounts for the Cauchy loss of pycolmap's refinement). ``covariance="pycolmap"`` takes
pycolmap's refinement covariance (computed for σ = 1 px, rotation in the quaternion-manifold
tangent = half the rotation vector), converted to the ROS parametrisation and scaled by the
residual variance; it overstates the spread by ~30 % at 1 px noise, hence not the default.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Sequence

import numpy as np

from .correspondence import CorrespondenceMatcher
from .distinct_hypothesis import SOURCE as DISTINCT_SOURCE
from .distinct_hypothesis import DistinctPointsSource
from .errors import CheckpointError, DatasetError, InputError
from .focal_check import CameraFit
from .guided import GuidedScore, MapPoints, guided_score
from .keypoint_grid import KeypointGrid
from .mapbundle import MapBundle, camera_to_pycolmap, pose_from_rigid3d
from .prior_hypothesis import NOTE as PRIOR_NOTE
from .query_reuse import QueryReuse
from .retrieval import covisible_expansion, prior_candidates, retrieve, tiny_image_descriptor
from .types import Camera, Features, LocalizationResult, Pose, rotvec_to_R
from .verification import Chooser, ImageMatches, VerificationConfig, Verifier, filter_distinctive, merge_best

if TYPE_CHECKING:
    from .datasets.base import PosedImage

#: the tracking prior's 2D–3D matches for a query the verification refused (None: no recent prior), see
#: :class:`semcond_core.prior_hypothesis.PriorHypothesisSource`
PriorSource = Callable[[Features, Camera], "ImageMatches | None"]

log = logging.getLogger(__name__)

#: identity keys that only change how many keypoints a query gets, not what the features are
QUERY_SIDE_KEYS = ("max_keypoints",)


@dataclass(frozen=True)
class LocalizerConfig:
    retrieval_k: int = 10            # map images matched per query (global retrieval)
    ransac_max_error: float = 12.0   # px, PnP RANSAC inlier threshold
    min_inliers: int = 30            # fewer PnP inliers → not localized
    max_keypoints: int | None = None  # query keypoints; None = the map's setting
    device: str = "auto"
    precision: str = "fp32"
    prior_k: int = 10                # map images matched when a pose prior is given
    refine: bool = True              # non-linear refinement after RANSAC
    min_inlier_ratio: float = 0.1    # sanity: inliers / 2D–3D matches
    fallback_to_retrieval: bool = True  # a prior that fails → try global retrieval
    covariance: str = "jacobian"     # jacobian | pycolmap | none
    ransac_seed: int = 0             # fixed seed: the same query gives the same pose
    verification: VerificationConfig = VerificationConfig()  # checks before a pose is returned (verification.py)
    matching: str = "segments"       # 2D–3D strategy: segments | union | points | per_image (semcond_core.correspondence)
    runtime: str = "auto"            # CNNs on CPU: auto (OpenVINO when installed) | torch | openvino (semcond_core.runtime)
    semantic_precision: str = "auto"  # semantic backbone on OpenVINO: auto (bf16 on native-bf16 CPUs) | fp32 | bf16


class Localizer:
    """Localize query images against ``bundle`` with ``method`` (which must match the map's features)."""

    def __init__(self, bundle: MapBundle, method, config: LocalizerConfig = LocalizerConfig()) -> None:
        if config.covariance not in ("jacobian", "pycolmap", "none"):
            raise InputError(f"LocalizerConfig.covariance must be jacobian | pycolmap | none, "
                             f"got {config.covariance!r}")
        bundle.check_identity(method.identity(), ignore=QUERY_SIDE_KEYS)
        self.bundle = bundle
        self.method = method
        self.config = config
        self._colmap_cams: dict[Camera, object] = {}
        self.last_extract_ms: float = 0.0
        self.runtime = "torch"           # what the CNNs run with (from_map applies config.runtime)
        import pycolmap

        self._refine_options = pycolmap.AbsolutePoseRefinementOptions()
        self.verifier = Verifier(config.verification)
        self._matcher = CorrespondenceMatcher(bundle, method, config.matching)
        self._map_points: MapPoints | None = None
        self._distinct: DistinctPointsSource | None = None

    @classmethod
    def from_map(cls, map_dir: str | Path, config: LocalizerConfig = LocalizerConfig()) -> "Localizer":
        """Load a map and build the method it was built with (``map.yaml`` settings), checking identity."""
        from .runtime import accelerate, check_semantic_precision

        check_semantic_precision(config.semantic_precision)      # before the map is opened
        bundle = MapBundle.load(map_dir)

        try:
            method = bundle.settings.build(device=config.device, precision=config.precision,
                                           max_keypoints=config.max_keypoints)
        except CheckpointError as err:  # its advice (pass --checkpoint, --no-reasoning) is for map build only
            gone = bundle.settings.missing_files()
            if not gone:
                raise
            flag, path = gone[0]
            raise CheckpointError(f"map {map_dir} was built with {flag} {path}, which is not there any more: put the "
                                  "file back at that path (map.yaml holds its hash) or rebuild the map") from err
        loc = cls(bundle, method, config)
        loc.runtime = accelerate(method, config.runtime, config.semantic_precision)
        return loc

    # ------------------------------------------------------------------ public
    def extract(self, image_bgr: np.ndarray) -> Features:
        """Query features (with a global descriptor). Sets ``last_extract_ms``."""
        img = np.asarray(image_bgr)
        if img.ndim not in (2, 3) or img.dtype != np.uint8 or (img.ndim == 3 and img.shape[2] != 3):
            raise InputError(f"query image must be uint8 BGR (H, W, 3) or grey (H, W), got {img.dtype} "
                             f"{img.shape}")
        t = time.perf_counter()
        feats = self.method.extract(img)
        if feats.global_descriptor is None:
            feats = replace(feats, global_descriptor=tiny_image_descriptor(img))
        self.last_extract_ms = (time.perf_counter() - t) * 1e3
        return feats

    def localize(self, image_bgr: np.ndarray, camera: Camera, prior: Pose | None = None) -> LocalizationResult:
        """Localize one BGR image taken with ``camera``; ``prior`` (cam_from_world) narrows retrieval."""
        self._check_camera(camera, (np.asarray(image_bgr).shape[1], np.asarray(image_bgr).shape[0]))
        t0 = time.perf_counter()
        feats = self.extract(image_bgr)
        res = self.localize_features(feats, camera, prior)
        timings = {"extract": self.last_extract_ms, **res.timings_ms}
        timings["total"] = (time.perf_counter() - t0) * 1e3
        return replace(res, timings_ms=timings)

    def localize_features(self, features: Features, camera: Camera, prior: Pose | None = None,
                          choose: Chooser | None = None, prior_source: PriorSource | None = None) -> LocalizationResult:
        """Localize from already extracted query features (see :meth:`extract`). ``choose`` may pick one
        place of a query the verification finds ambiguous (:class:`~semcond_core.verification.Verifier`;
        the node's tracking prior, :meth:`semcond_core.gating.PoseGate.choose`). ``prior_source``: for a query
        refused as ``ambiguous``, matches guided by the tracking prior; the verification runs again with
        them as one more hypothesis, and a pose it then accepts is marked ``disambiguated`` (never an anchor). An
        ``ambiguous`` refusal also gets the verification's second passes (``VerificationConfig.distinct_pass``, before the
        prior's, and ``expand_images``, a retry with the best retrieved images' covisible neighbours)."""
        t0 = time.perf_counter()
        self._check_camera(camera, tuple(features.image_size))
        timings = {"retrieval": 0.0, "matching": 0.0, "pnp": 0.0}
        if len(features) == 0:
            return self._fail("no keypoints in the query image", 0, 0, timings, t0)
        notes = ""
        if prior is not None:
            t = time.perf_counter()
            cand = prior_candidates(self.bundle, prior, self.config.prior_k)
            timings["retrieval"] += (time.perf_counter() - t) * 1e3
            res = self._attempt(features, camera, cand, timings, t0, choose, prior_source=prior_source)
            if res.success or not self.config.fallback_to_retrieval:
                return res
            notes = f"pose prior failed ({res.reason}); used global retrieval"
            log.debug(notes)
        if features.global_descriptor is None:
            raise InputError("query features have no global descriptor: extract them with Localizer.extract()")
        t = time.perf_counter()
        k, more = self.config.retrieval_k, self.config.verification.extra_images if self.config.verification.enabled else 0
        cand = retrieve(features.global_descriptor, self.bundle.global_descriptors, k + more)
        timings["retrieval"] += (time.perf_counter() - t) * 1e3
        reuse = QueryReuse()      # what the covisible retry takes from the first attempt (query_reuse)
        res = self._attempt(features, camera, cand[:k], timings, t0, choose, cand[k:], prior_source, reuse)
        n_more = self.config.verification.expand_images if self.config.verification.enabled else 0
        if not res.success and n_more > 0 and res.reason.startswith("ambiguous"):
            more_cand = covisible_expansion(self.bundle, cand[:k], n_more)
            if len(more_cand):
                t_more = time.perf_counter()
                again = self._attempt(features, camera, np.concatenate([cand[:k], more_cand]), dict(res.timings_ms),
                                      t0, choose, cand[k:], prior_source, reuse)
                again.timings_ms["expanded"] = (time.perf_counter() - t_more) * 1e3
                res = again if again.success else replace(
                    res, reason=f"{res.reason} [{len(more_cand)} covisible images more: {again.reason[:120]}]",
                    timings_ms={**again.timings_ms})
        if notes:
            res = replace(res, reason=f"{notes}: {res.reason}" if res.reason else notes)
        return res

    # ------------------------------------------------------------------ internals
    def _check_camera(self, camera: Camera, size: tuple[int, int]) -> None:
        if not isinstance(camera, Camera):
            raise InputError(f"camera must be a semcond_core.types.Camera, got {type(camera).__name__}")
        if (camera.width, camera.height) != (int(size[0]), int(size[1])):
            raise InputError(f"camera is {camera.width}x{camera.height} but the image is {size[0]}x{size[1]}: "
                             "the intrinsics do not belong to this image (scale them with Camera.scaled)")

    def _colmap_camera(self, camera: Camera):
        cam = self._colmap_cams.get(camera)
        if cam is None:
            cam = camera_to_pycolmap(camera, 1)
            self._colmap_cams[camera] = cam
        return cam

    def _fail(self, reason: str, num_matches: int, num_inliers: int, timings: dict, t0: float,
              retrieved: tuple[str, ...] = ()) -> LocalizationResult:
        timings = dict(timings)
        timings["total"] = (time.perf_counter() - t0) * 1e3
        return LocalizationResult(False, None, int(num_inliers), int(num_matches), None, timings, retrieved, reason)

    def image_matches(self, features: Features, candidates: Sequence[int], ratio: bool = False) -> list[ImageMatches]:
        """Match the query against map images ``candidates``: per image, the matches with a 3D point
        (and, with ``ratio``, each match's second-best/best similarity, see ``second_best_scores``).
        Each image is matched restricted to its keypoints with a 3D point (``segments``) unless the
        strategy is ``per_image`` (:meth:`CorrespondenceMatcher.per_image`)."""
        from .matching import second_best_scores

        out = []
        for j, ref, table, m in self._matcher.per_image(features, candidates):
            if len(m) == 0:
                continue
            pids = table[np.asarray(m.idx1, np.int64)]
            ok = pids >= 0
            sc = np.asarray(m.scores, np.float32)
            r = None
            if ratio:
                r = second_best_scores(features, ref, m, self.config.verification.ratio_exclude_px)[ok]
                r = np.where(sc[ok] > 0, np.maximum(r, 0) / np.maximum(sc[ok], 1e-12), 1.0).astype(np.float32)
            out.append(ImageMatches(j, np.asarray(m.idx0, np.int64)[ok], pids[ok], sc[ok], r))
        return out

    def correspondences(self, features: Features, candidates: Sequence[int]) -> tuple[np.ndarray, np.ndarray,
                                                                                        np.ndarray]:
        """Match the query against map images ``candidates`` → (query keypoint idx, point3D id, score),
        one row per query keypoint (the best-scoring 3D point when several matched), with the
        ``config.matching`` strategy (:mod:`semcond_core.correspondence`). With verification on, the
        localizer uses :meth:`image_matches` instead: its hypotheses need the matches grouped per image,
        so ``union`` / ``points`` only apply when ``verification.enabled`` is false."""
        return self._matcher(features, candidates)

    def _solve(self, p2d: np.ndarray, p3d: np.ndarray, camera: Camera, want_cov: bool = False,
               refine: bool | None = None, max_trials: int | None = None) -> dict | None:
        """PnP RANSAC (+ refinement) with the configured options; pycolmap's dict or None."""
        import pycolmap

        cfg = self.config
        est = pycolmap.AbsolutePoseEstimationOptions()
        est.ransac.max_error = float(cfg.ransac_max_error)
        est.ransac.random_seed = int(cfg.ransac_seed)
        if max_trials is not None:
            est.ransac.max_num_trials = int(max_trials)
        cam = self._colmap_camera(camera)
        if cfg.refine if refine is None else refine:
            return pycolmap.estimate_and_refine_absolute_pose(p2d + 0.5, p3d, cam, est, self._refine_options,
                                                              return_covariance=want_cov)
        return pycolmap.estimate_absolute_pose(p2d + 0.5, p3d, cam, est)

    def _solve_pose(self, p2d: np.ndarray, p3d: np.ndarray, camera: Camera,
                    final: bool = True) -> tuple[Pose, np.ndarray] | None:
        """(pose, inlier mask) or None; ``final=False`` (a hypothesis): capped RANSAC, refined only with
        ``verification.refine_hypotheses``."""
        if len(p2d) < 4:
            return None
        vcfg = self.config.verification
        ret = self._solve(p2d, p3d, camera) if final else self._solve(
            p2d, p3d, camera, refine=vcfg.refine_hypotheses, max_trials=vcfg.hypothesis_max_trials)
        if ret is None:
            return None
        try:
            return pose_from_rigid3d(ret["cam_from_world"]), np.asarray(ret["inlier_mask"], bool).ravel()
        except ValueError:
            return None

    def _attempt(self, features: Features, camera: Camera, candidates: np.ndarray, timings: dict,
                 t0: float, choose: Chooser | None = None, extra: Sequence[int] = (),
                 prior_source: PriorSource | None = None, reuse: QueryReuse | None = None) -> LocalizationResult:
        cfg = self.config
        vcfg = cfg.verification
        names = tuple(self.bundle.names[int(i)] for i in candidates)
        if len(candidates) == 0:
            return self._fail("no map image to match against", 0, 0, timings, t0, names)
        t = time.perf_counter()
        if vcfg.enabled or cfg.matching in ("segments", "per_image"):
            ratio = vcfg.enabled and vcfg.max_ratio is not None
            groups = reuse.image_matches(lambda c: self.image_matches(features, c), candidates) \
                if reuse is not None and not ratio else self.image_matches(features, candidates, ratio=ratio)
            q, pids, _ = merge_best(groups)[:3]
        else:
            groups = []
            q, pids, _ = self.correspondences(features, candidates)
        if vcfg.enabled:
            n_all = sum(len(g.q) for g in groups)
            groups = filter_distinctive(groups, vcfg.max_ratio)
            n_kept = sum(len(g.q) for g in groups)
            if n_all >= max(cfg.min_inliers, 4) > n_kept:
                timings["matching"] += (time.perf_counter() - t) * 1e3
                return self._fail(f"low_distinctiveness: {n_kept} of {n_all} 2D-3D matches pass the ratio test "
                                  f"(second/best C_f <= {vcfg.max_ratio:g})", n_all, 0, timings, t0, names)
            q, pids, _ = merge_best(groups)[:3]
        timings["matching"] += (time.perf_counter() - t) * 1e3
        n = len(q)
        if n < max(cfg.min_inliers, 4):
            return self._fail(f"only {n} 2D-3D matches (< {max(cfg.min_inliers, 4)})", n, 0, timings, t0, names)
        final_cov: dict[int, tuple[Pose, np.ndarray]] = {}   # re-solved poses' covariances, from the re-solve's job

        def solve(a: np.ndarray, b: np.ndarray, final: bool) -> tuple[Pose, np.ndarray] | None:
            ret = self._solve_pose(a, b, camera, final)
            if final and ret is not None and vcfg.enabled and cfg.covariance == "jacobian":
                # the covariance computed below for the winner's own correspondences (keypoints[q], points(pids),
                # q, pids = the solve's inliers): the same values, on the pool's thread while the caller decides
                final_cov[id(ret[0])] = (ret[0], self._covariance(ret[0], a[ret[1]], b[ret[1]], camera))
            return ret
        prepared, pre_ms = None, 0.0
        if vcfg.enabled and not len(extra):   # the group PnPs run on the verifier's threads during the merged PnP
            t = time.perf_counter()
            prepared = self.verifier.prepare(groups, features.keypoints, self.bundle.points_xyz, solve,
                                             self._shared_points, known=None if reuse is None else reuse.group_solves)
            pre_ms = (time.perf_counter() - t) * 1e3
        t = time.perf_counter()
        p2d = features.keypoints[q].astype(np.float64)
        p3d = self.bundle.points_xyz(pids)
        want_cov = cfg.covariance == "pycolmap"
        ret = self._solve(p2d, p3d, camera, want_cov)
        if ret is None:
            timings["pnp"] += (time.perf_counter() - t) * 1e3
            return self._fail(f"PnP RANSAC found no pose from {n} 2D-3D matches", n, 0, timings, t0, names)
        try:
            pose = pose_from_rigid3d(ret["cam_from_world"])
        except ValueError:
            timings["pnp"] += (time.perf_counter() - t) * 1e3
            return self._fail("PnP returned a non-finite pose", n, 0, timings, t0, names)
        inl = np.asarray(ret["inlier_mask"], bool).ravel()
        n_inl = int(inl.sum())
        timings["pnp"] += (time.perf_counter() - t) * 1e3
        factor, fit = 1.0, CameraFit()
        merged_cov: list[np.ndarray] = []     # the merged pose's covariance, computed while the verifier waits
        if vcfg.enabled:
            t = time.perf_counter()
            extra_groups = self.image_matches(features, extra) if len(extra) else []
            scorer = None
            if vcfg.whole_map:
                scorer = reuse.scorer if reuse is not None and reuse.scorer is not None else \
                    self._guided_scorer(features, camera)
                if reuse is not None:
                    reuse.scorer = scorer

            idle_ms = [0.0]

            def idle() -> None:   # the merged pose leads; counted in the "pnp" stage, where the covariance is
                # otherwise computed
                if cfg.covariance == "jacobian" and not merged_cov:
                    t_cov = time.perf_counter()
                    merged_cov.append(self._covariance(pose, p2d[inl], p3d[inl], camera))
                    idle_ms[0] += (time.perf_counter() - t_cov) * 1e3
            added: list[tuple[str, ImageMatches]] = []     # the second pass's distinct-points matches

            def verify(prior_matches: ImageMatches | None = None):
                return self.verifier.verify(groups, features.keypoints, camera, self.bundle.points_xyz, solve, pose,
                                            self._shared_points, scorer, choose, extra_groups, prepared=prepared,
                                            prior=prior_matches, idle=idle, added=added)
            verdict = verify()
            if not verdict.accepted and vcfg.distinct_pass and vcfg.whole_map and verdict.reason.startswith("ambiguous"):
                t_pass = time.perf_counter()     # the true place may be retrieved yet in no hypothesis (distinct_hypothesis)
                matches = reuse.distinct(lambda: self._distinct_source().matches(features, camera)) \
                    if reuse is not None else self._distinct_source().matches(features, camera)
                if matches is not None:
                    added.append((DISTINCT_SOURCE, matches))
                    verdict = self._with_distinct_points(verify, matches)
                timings["distinct_pass"] = (time.perf_counter() - t_pass) * 1e3
            if not verdict.accepted and prior_source is not None and verdict.reason.startswith("ambiguous"):
                t_prior = time.perf_counter()
                matches = prior_source(features, camera)     # None: no recent prior, or too few matches
                if matches is not None:   # the second pass reuses the first one's group PnPs (``prepared``)
                    verdict = self._with_prior_source(verify, matches)
                    timings["prior_source"] = (time.perf_counter() - t_prior) * 1e3
            if verdict.accepted and verdict.q is not None:   # another hypothesis won: its own solution
                merged_cov.clear()
                pose, q, pids = verdict.pose, verdict.q, verdict.pids
                p2d, p3d = features.keypoints[q].astype(np.float64), self.bundle.points_xyz(pids)
                inl = np.ones(len(q), bool)
                n_inl = len(q)
                want_cov = False
            if verdict.accepted:
                parallax = self.bundle.parallax_deg(pids[inl]) if vcfg.min_parallax_deg is not None else None
                verdict_reason, fit = self.verifier.sanity(pose, p2d[inl], p3d[inl], camera, parallax=parallax)
            else:
                verdict_reason = verdict.reason
            timings["verify"] = (time.perf_counter() - t) * 1e3 + pre_ms - idle_ms[0]
            timings["pnp"] += idle_ms[0]
            if verdict_reason:
                return self._fail(verdict_reason, n, n_inl, timings, t0, names)
            factor = verdict.covariance_factor
        t = time.perf_counter()
        reason = self._sanity(pose, p3d[inl], n, n_inl)
        if reason:
            timings["pnp"] += (time.perf_counter() - t) * 1e3
            return self._fail(reason, n, n_inl, timings, t0, names)
        cov = None
        if cfg.covariance != "none":
            if want_cov and ret.get("covariance") is not None:
                sigma2 = residual_variance(pose, p2d[inl], p3d[inl], camera)
                cov = colmap_covariance_to_ros(np.asarray(ret["covariance"]), pose) * sigma2
            elif merged_cov:
                cov = merged_cov[0]
            elif final_cov.get(id(pose), (None,))[0] is pose:    # (the pose is kept: its id is not reused)
                cov = final_cov[id(pose)][1]
            else:
                cov = self._covariance(pose, p2d[inl], p3d[inl], camera)
            cov = fit.inflate(cov, factor)    # + what the focal length's own uncertainty moves (focal_check)
            if vcfg.enabled and vcfg.consistency is not None:   # + the map's own images' disagreement, at this depth
                cov = cov + self.bundle.consistency(vcfg.consistency).covariance(pose, inlier_depth(pose, p3d[inl]))
            if not np.all(np.isfinite(cov)):   # degenerate geometry: no certainty to claim, so no pose
                timings["pnp"] += (time.perf_counter() - t) * 1e3
                return self._fail("degenerate: the pose's covariance is not finite", n, n_inl, timings, t0, names)
        timings["pnp"] += (time.perf_counter() - t) * 1e3
        timings["total"] = (time.perf_counter() - t0) * 1e3
        return LocalizationResult(True, pose, n_inl, n, cov, dict(timings), names, "",
                                  verdict.disambiguated if vcfg.enabled else "")

    def _covariance(self, pose: Pose, p2d: np.ndarray, p3d: np.ndarray, camera: Camera) -> np.ndarray:
        """The Jacobian covariance of ``pose`` on its inliers (before the verdict's factor)."""
        return pose_covariance(pose, p2d, p3d, camera,
                               loss_scale=self._refine_options.loss_function_scale if self.config.refine else None)

    @staticmethod
    def _with_distinct_points(verify: Callable, matches: ImageMatches):
        """The verdict once the distinct-points ``matches`` are weighed too (already in ``verify``'s sources): the same
        rules decide; a refusal says that they were weighed."""
        again = verify()
        if again.accepted:
            return again
        return replace(again, reason=f"{again.reason} [with the map's distinct points ({len(matches.q)} matches)]")

    def _distinct_source(self) -> DistinctPointsSource:
        if self._distinct is None:
            self._distinct = DistinctPointsSource(self)
        return self._distinct

    @staticmethod
    def _with_prior_source(verify: Callable, matches: ImageMatches):
        """The verdict once the prior-guided ``matches`` are weighed too (``verify(matches)``); an accepted pose
        is marked ``disambiguated``: the prior helped, so it is no anchor."""
        again = verify(matches)
        note = f"with the {PRIOR_NOTE} ({len(matches.q)} matches)"
        if again.accepted:
            return replace(again, disambiguated=f"{again.disambiguated} [{note}]" if again.disambiguated else
                           f"prior_hypothesis: accepted {note}")
        return replace(again, reason=f"{again.reason} [{note}]")

    def prepare_matching(self, max_images: int = 64) -> int:
        """Prepare the matching state of the first ``max_images`` map images now (the node's warm-up), so
        that no query pays for it; returns how many were prepared."""
        return self._matcher.prepare(range(min(int(max_images), len(self.bundle.names))))

    def map_points(self) -> MapPoints:
        """The map's points indexed for whole-map scoring, with their twins (built on first use: reads every
        map image's features once; the node calls it in its warm-up)."""
        if self._map_points is None:
            self._map_points = MapPoints.from_bundle(self.bundle)
            g = self.config.verification.guided
            # the distinct-evidence rule's index, up front for maps small enough (a large map computes the
            # twins of the points it scores, once each: the whole index is O(N²))
            if self.config.verification.min_distinct > 0 and len(self._map_points) <= g.twins_up_front_max_points:
                self._map_points.twins(g.min_similarity, g.twin_separation)
        return self._map_points

    def _guided_scorer(self, features: Features, camera: Camera):
        """pose → whole-map guided score of ``features`` (:mod:`semcond_core.guided`), once per pose object: the
        verification's second pass (the prior-guided hypothesis) weighs the first pass's poses again."""
        points, cfg = self.map_points(), self.config.verification.guided
        grid = KeypointGrid(np.asarray(features.keypoints, np.float64), cfg.radius_px)   # once for all poses
        seen: dict[int, tuple[Pose, GuidedScore]] = {}

        def score(pose: Pose) -> GuidedScore:
            hit = seen.get(id(pose))
            if hit is None:        # pool threads may race to the same pose: the same result, computed twice
                hit = seen[id(pose)] = (pose, guided_score(pose, camera, features, points, cfg, grid=grid))
            return hit[1]
        return score

    def _shared_points(self, i: int) -> dict[int, int]:
        return dict(self.bundle.covisibility(int(i)))

    def _sanity(self, pose: Pose, inlier_xyz: np.ndarray, n: int, n_inl: int) -> str:
        cfg = self.config
        if n_inl < cfg.min_inliers:
            return f"{n_inl} PnP inliers < min_inliers {cfg.min_inliers} ({n} 2D-3D matches)"
        if n_inl < cfg.min_inlier_ratio * n:
            return f"inlier ratio {n_inl}/{n} below {cfg.min_inlier_ratio:g}"
        depth = pose.transform(inlier_xyz)[:, 2]
        if np.mean(depth > 0) < 0.99:
            return f"{int(np.sum(depth <= 0))} inlier points behind the camera"
        return ""


# ------------------------------------------------------------------------------------------- covariance

def _residuals(pose: Pose, p2d: np.ndarray, p3d: np.ndarray, camera: Camera) -> np.ndarray:
    return (camera.project(pose.transform(p3d)) - p2d).ravel()


def inlier_depth(pose: Pose, p3d: np.ndarray) -> float:
    """Median depth of the points ``p3d`` in front of the camera at ``pose`` (0 when none is)."""
    z = (np.asarray(p3d, np.float64).reshape(-1, 3) @ pose.R.T + pose.t)[:, 2]
    z = z[z > 0]
    return float(np.median(z)) if len(z) else 0.0


def residual_variance(pose: Pose, p2d: np.ndarray, p3d: np.ndarray, camera: Camera) -> float:
    """Per-coordinate reprojection variance σ² = Σ r² / (2n − 6) of the given (inlier) points, px²."""
    r = _residuals(pose, p2d, p3d, camera)
    return float(np.sum(r ** 2) / max(len(r) - 6, 1))


def _ros_perturbed(pose: Pose, d: np.ndarray) -> Pose:
    """cam_from_world after perturbing world_from_camera by (δc, δθ) in ROS order."""
    R_wc = rotvec_to_R(d[3:]) @ pose.R.T
    c = pose.center + d[:3]
    return Pose(R_wc.T, -R_wc.T @ c)


def _jacobian(pose: Pose, p2d: np.ndarray, p3d: np.ndarray, camera: Camera, eps: float = 1e-6) -> np.ndarray:
    """(n, 2, 6) derivative of each point's reprojection residual w.r.t. the ROS-order perturbation."""
    J = np.empty((2 * len(p2d), 6))
    for k in range(6):
        d = np.zeros(6)
        d[k] = eps
        rp = _residuals(_ros_perturbed(pose, d), p2d, p3d, camera)
        d[k] = -eps
        rm = _residuals(_ros_perturbed(pose, d), p2d, p3d, camera)
        J[:, k] = (rp - rm) / (2 * eps)
    return J.reshape(-1, 2, 6)


def pose_covariance(pose: Pose, p2d: np.ndarray, p3d: np.ndarray, camera: Camera,
                    loss_scale: float | None = 1.0) -> np.ndarray:
    """6×6 ROS-order covariance of world_from_camera estimated from the reprojection residuals.

    ``loss_scale=None``: least squares, ``σ² (JᵀJ)⁻¹`` with ``σ² = Σ r² / (2n − 6)``. Otherwise the
    estimate is taken to be what pycolmap's refinement computes — a Cauchy M-estimate with that
    scale (px) — and the covariance is the Gauss–Newton sandwich ``H⁻¹ B H⁻¹`` with
    ``H = Σ Jᵢᵀ (ρ'ᵢ I + 2ρ''ᵢ rᵢrᵢᵀ) Jᵢ`` and ``B = σ_w² JᵀJ``, ``σ_w² = Σ ρ'ᵢ² ‖rᵢ‖² / (2n − 6)``
    (ρ of the squared residual norm). On synthetic 1 px noise it matches the Monte-Carlo spread of
    pycolmap's estimate within ~5 %, where ``σ²(JᵀJ)⁻¹`` is ~10–15 % low (the robust estimator is
    less efficient than least squares) and pycolmap's own covariance ~30 % high.
    """
    p2d = np.asarray(p2d, np.float64).reshape(-1, 2)
    p3d = np.asarray(p3d, np.float64).reshape(-1, 3)
    J = _jacobian(pose, p2d, p3d, camera)
    r = _residuals(pose, p2d, p3d, camera).reshape(-1, 2)
    dof = max(2 * len(r) - 6, 1)
    JtJ = np.einsum("nai,naj->ij", J, J)
    if loss_scale is None:
        cov = np.linalg.pinv(JtJ) * float(np.sum(r ** 2) / dof)
    else:
        a2 = float(loss_scale) ** 2
        sq = np.sum(r ** 2, axis=1)
        w = 1.0 / (1.0 + sq / a2)                 # ρ'(s) of Cauchy ρ(s) = a² log(1 + s/a²)
        w2 = -w ** 2 / a2                          # ρ''(s)
        W = w[:, None, None] * np.eye(2) + 2.0 * w2[:, None, None] * r[:, :, None] * r[:, None, :]
        H = np.einsum("nai,nab,nbj->ij", J, W, J)
        if np.linalg.eigvalsh(0.5 * (H + H.T)).min() <= 0:  # far from the minimum: IRLS weights only
            H = np.einsum("n,nai,naj->ij", w, J, J)
        Hi = np.linalg.pinv(H)
        cov = Hi @ (JtJ * float(np.sum(w ** 2 * sq) / dof)) @ Hi
    return 0.5 * (cov + cov.T)


def colmap_covariance_to_ros(cov: np.ndarray, pose: Pose) -> np.ndarray:
    """pycolmap's cam_from_world covariance → ROS order of world_from_camera (same pixel σ).

    pycolmap orders it (rotation, translation) with the rotation in Ceres' quaternion-manifold
    tangent, a left perturbation ``q' = [cos|δ|, sin|δ| δ/|δ|] ⊗ q`` (rotation vector ``ω = 2δ``,
    ``R' = Exp(ω) R``) and ``t' = t + δt``. To first order ``δθ = −2 Rᵀ δ`` and
    ``δc = −2 Rᵀ [t]× δ − Rᵀ δt``.
    """
    R, t = pose.R, pose.t
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]], dtype=np.float64)
    A = np.zeros((6, 6))
    A[:3, :3] = -2.0 * R.T @ tx
    A[:3, 3:] = -R.T
    A[3:, :3] = -2.0 * R.T
    out = A @ np.asarray(cov, np.float64) @ A.T
    return 0.5 * (out + out.T)


# ------------------------------------------------------------------------------------------- CLI

def map_camera_for_guess(image: PosedImage, map_cameras: Sequence[Camera]) -> PosedImage:
    """``image`` with the map's camera when its own is only the no-information guess (no calibration, no EXIF:
    ``f = 1.2·max(W, H)``, :data:`~semcond_core.camera_priors.SOURCE_DEFAULT`) and the map has exactly one camera
    of its size (a guessed focal length misplaces the pose). A calibrated or EXIF-informed camera is kept, and so
    is the guess when the map has none or several of that size. (The node without CameraInfo is not the same
    rule: it takes the map's first camera, scaled to the image when the aspect allows.)"""
    from .camera_priors import SOURCE_DEFAULT

    prior = image.camera_prior
    if prior is None or prior.source != SOURCE_DEFAULT:
        return image
    size = (image.camera.width, image.camera.height)
    same = {c for c in map_cameras if (c.width, c.height) == size}
    return replace(image, camera=same.pop()) if len(same) == 1 else image


def report_camera_guesses(before: Sequence[PosedImage], after: Sequence[PosedImage],
                          map_cameras: Sequence[Camera]) -> int:
    """Log what :func:`map_camera_for_guess` did to the queries (``before`` → ``after``): one info line for those
    that took the map's camera, one warning for those that keep the guess 1.2·max(W, H) (the map has none or
    several cameras of their size), which the camera-fit check will then often refuse (``camera_mismatch``).
    Returns how many keep the guess."""
    from .camera_priors import SOURCE_DEFAULT

    took = sum(a.camera is not b.camera for a, b in zip(after, before))
    if took:
        log.info("%d query images have neither a calibration nor an EXIF focal length: they use the map's camera of "
                 "their size", took)
    kept = [a for a, b in zip(after, before) if a.camera is b.camera and a.camera_prior is not None
            and a.camera_prior.source == SOURCE_DEFAULT]
    if kept:
        sizes = {(im.camera.width, im.camera.height) for im in kept}
        counts = [sum((c.width, c.height) == wh for c in set(map_cameras)) for wh in sizes]
        why = " or ".join(w for w, hit in (("no camera", 0 in counts), ("several cameras", max(counts) > 1)) if hit)
        log.warning("%d of %d query images (%s) keep the guessed focal length 1.2·max(W, H): no calibration, no "
                    "EXIF focal length and the map has %s of their size; the camera-fit check will refuse many of "
                    "them (camera_mismatch). Give the queries their intrinsics ('fx fy cx cy width height' in "
                    "intrinsics.txt in their folder, or a calibrated dataset)", len(kept), len(after),
                    ", ".join(f"{w}x{h}" for w, h in sorted(sizes)), why)
    return len(kept)


def cli_localize(args) -> int:
    """``semcond localize MAPDIR DATASET [--frames SEL] --results FILE``."""
    import sys

    from tqdm import tqdm

    from .datasets import load_dataset
    from .evaluation import evaluate_localization
    from .results_io import covariance_path, failures_path, write_covariances, write_failures, write_results

    config = LocalizerConfig(retrieval_k=args.retrieval_k, ransac_max_error=args.ransac_max_error,
                             min_inliers=args.min_inliers, max_keypoints=args.max_keypoints,
                             device=args.device, precision=args.precision,
                             semantic_precision=args.semantic_precision)
    loc = Localizer.from_map(args.map, config)
    dataset = load_dataset(args.dataset, args.frames)
    images = tuple(map_camera_for_guess(im, loc.bundle.cameras) for im in dataset.images)
    report_camera_guesses(dataset.images, images, loc.bundle.cameras)
    dataset = replace(dataset, images=images)
    poses: dict[str, Pose] = {}
    covs: dict[str, np.ndarray] = {}
    failed: list[tuple[str, str]] = []
    totals: list[float] = []
    for im in tqdm(dataset.images, desc="localize", unit="img"):
        res = loc.localize(im.load_image(), im.camera)
        totals.append(res.timings_ms.get("total", 0.0))
        if res.success:
            poses[im.name] = res.pose
            if res.covariance is not None:
                covs[im.name] = res.covariance
        else:
            failed.append((im.name, res.reason))
            log.debug("%s not localized: %s", im.name, res.reason)
    write_results(args.results, poses)
    write_covariances(covariance_path(args.results), covs)
    write_failures(failures_path(args.results), dict(failed))
    n = len(dataset.images)
    if failed:
        log.warning("%d/%d frames not localized (not written to %s), e.g. %s: %s", len(failed), n,
                    args.results, failed[0][0], failed[0][1])
    sys.stdout.write(f"localized {len(poses)}/{n} frames against {args.map} "
                     f"(median {np.median(totals):.0f} ms per frame); results: {args.results}\n")
    gt = {im.name: im.cam_from_world for im in dataset.images if im.cam_from_world is not None}
    if gt and len(gt) == n:
        sys.stdout.write(evaluate_localization(poses, gt, covs, dict(failed)).format_table() + "\n")
    if not poses:
        raise DatasetError(f"none of the {n} frames of {args.dataset!r} could be localized against {args.map}: "
                           "does the dataset show the mapped scene, with the right intrinsics?")
    return 0
