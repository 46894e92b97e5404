"""Pose metrics: 7Scenes/hloc-style absolute localization errors and SuperGlue-style relative-pose AUC.

Absolute (hloc): the translation error is the distance between camera centres (metres), the rotation
error the angle of ``R_est R_gtᵀ`` (degrees). A query without an estimate counts as an infinite error
in both; nothing is ever substituted for it, so medians and recalls are over *all* queries.

Relative (SuperGlue / LoFTR): rotation angle error and the angle between translation directions,
made sign-invariant (``min(a, 180 − a)``) because an essential matrix fixes t only up to sign and
scale. A pair's pose error is the larger of the two; :func:`pose_auc` integrates the cumulative
error curve up to each threshold.
"""
from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from .errors import DatasetError, InputError
from .types import Pose

log = logging.getLogger(__name__)

# (translation metres, rotation degrees), the 7-Scenes / hloc / Cambridge thresholds.
THRESHOLDS: tuple[tuple[float, float], ...] = (
    (0.01, 1), (0.02, 2), (0.03, 3), (0.05, 5), (0.25, 2), (0.5, 5), (5.0, 10))

#: a localized query further off than this (metres, degrees) is a *wrong pose*
WRONG_POSE: tuple[float, float] = (0.5, 5.0)
#: chi²₃(0.997): a position error inside the 3σ ellipsoid has NEES ≤ this
NEES_3SIGMA: float = 14.2


def recall_key(t_m: float, r_deg: float) -> str:
    """JSON key of a threshold pair, e.g. ``"0.05m,5deg"``."""
    return f"{t_m:g}m,{r_deg:g}deg"


def rotation_angle_deg(R: np.ndarray) -> float:
    """Rotation angle of a 3×3 rotation matrix in degrees, accurate near 0° and 180°.

    Uses ``atan2(‖vee(R − Rᵀ)‖, tr R − 1)`` (= atan2(2 sin θ, 2 cos θ)), which avoids the loss of
    precision of ``arccos`` near 0 and never leaves its domain.
    """
    R = np.asarray(R, dtype=np.float64)
    s = np.linalg.norm([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    c = np.trace(R) - 1.0
    return math.degrees(math.atan2(s, c))


def pose_error(est: Pose, gt: Pose) -> tuple[float, float]:
    """(camera-centre distance in metres, rotation angle of R_est R_gtᵀ in degrees)."""
    dt = float(np.linalg.norm(est.center - gt.center))
    dr = rotation_angle_deg(est.R @ gt.R.T)
    return dt, dr


def _finite_or_none(x: float) -> float | None:
    return None if not math.isfinite(x) else float(x)


def position_nees(est: Pose, gt: Pose, covariance: np.ndarray) -> float:
    """Normalised estimation error squared of the camera centre, ``eᵀ Σ⁻¹ e`` with ``e = c_est − c_gt``.

    ``covariance`` is the published 6×6 (ROS order, position first) or its 3×3 position block, in the
    map frame. A singular or non-finite covariance gives ``inf`` (it claims certainty it cannot have).
    """
    cov = np.asarray(covariance, dtype=np.float64)
    if cov.shape == (6, 6):
        cov = cov[:3, :3]
    if cov.shape != (3, 3):
        raise InputError(f"position covariance must be 3x3 or 6x6, got {cov.shape}")
    if not np.all(np.isfinite(cov)):
        return math.inf
    e = est.center - gt.center
    try:
        return float(e @ np.linalg.solve(0.5 * (cov + cov.T), e))
    except np.linalg.LinAlgError:
        return math.inf


def is_wrong_pose(t_err: float, r_err: float) -> bool:
    """A *localized* query off by more than :data:`WRONG_POSE` (0.5 m or 5°)."""
    return math.isfinite(t_err) and math.isfinite(r_err) and (t_err > WRONG_POSE[0] or r_err > WRONG_POSE[1])


@dataclass(frozen=True)
class LocalizationMetrics:
    """hloc-style metrics over all queries (unlocalized = infinite error).

    ``recall`` maps :func:`recall_key` strings to the fraction (0..1) of queries within both
    thresholds. ``errors`` holds (name, translation m, rotation deg) per query, ``inf`` when the
    query was not localized. Medians can be ``inf`` (when at least half the queries failed).

    Wrong poses: ``wrong_count`` localized queries more than 0.5 m or 5° off, ``wrong_fraction`` =
    that count over *all* queries. Covariance honesty (only when covariances were given):
    ``nees`` per query (name → position NEES, localized queries with a covariance),
    ``nees_median`` and ``within_3sigma_fraction`` (share of those with NEES ≤ 14.2); None without.
    """

    num_queries: int
    localized_fraction: float
    median_translation_m: float
    median_rotation_deg: float
    recall: dict[str, float]
    errors: tuple[tuple[str, float, float], ...] = field(repr=False)
    wrong_count: int = 0
    wrong_fraction: float = 0.0
    nees: dict[str, float] = field(default_factory=dict, repr=False)
    nees_median: float | None = None
    within_3sigma_fraction: float | None = None
    reasons: dict[str, str] = field(default_factory=dict, repr=False)

    @property
    def wrong_names(self) -> tuple[str, ...]:
        return tuple(n for n, t, r in self.errors if is_wrong_pose(t, r))

    def to_json(self) -> dict:
        """JSON-ready dict. Infinite values (medians, per-query errors of failed queries) become ``null``."""
        def query(n: str, t: float, r: float) -> dict:
            q = {"name": n, "translation_m": _finite_or_none(t), "rotation_deg": _finite_or_none(r),
                 "localized": math.isfinite(t) and math.isfinite(r), "wrong": is_wrong_pose(t, r)}
            if n in self.nees:
                q["nees"] = _finite_or_none(self.nees[n])
            if n in self.reasons:
                q["reason"] = self.reasons[n]
            return q

        return {
            "num_queries": self.num_queries,
            "localized_fraction": self.localized_fraction,
            "median_translation_m": _finite_or_none(self.median_translation_m),
            "median_rotation_deg": _finite_or_none(self.median_rotation_deg),
            "recall": dict(self.recall),
            "wrong_fraction": self.wrong_fraction,
            "wrong_count": self.wrong_count,
            "wrong_names": list(self.wrong_names),
            "nees_median": None if self.nees_median is None else _finite_or_none(self.nees_median),
            "within_3sigma_fraction": self.within_3sigma_fraction,
            "per_query": [query(n, t, r) for n, t, r in self.errors],
        }

    def honesty_line(self) -> str:
        """One line for captions: wrong poses and covariance honesty."""
        s = f"wrong poses {self.wrong_count}/{self.num_queries}"
        if self.within_3sigma_fraction is not None:
            med = "inf" if not math.isfinite(self.nees_median) else f"{self.nees_median:.2f}"
            s += f", NEES median {med}, within 3σ {100 * self.within_3sigma_fraction:.0f} %"
        return s

    def format_table(self) -> str:
        """A small human-readable table: counts, medians, and recall per threshold in %."""
        def fmt_med(v: float, scale: float, unit: str) -> str:
            return f"{v * scale:.2f} {unit}" if math.isfinite(v) else "inf (≥ half not localized)"

        rows = [
            ("queries", f"{self.num_queries}"),
            ("localized", f"{100 * self.localized_fraction:.1f} %"),
            ("median translation", fmt_med(self.median_translation_m, 100.0, "cm")),
            ("median rotation", fmt_med(self.median_rotation_deg, 1.0, "deg")),
        ]
        for (t, r) in THRESHOLDS:
            key = recall_key(t, r)
            label = f"within {t * 100:g} cm, {r:g} deg" if t < 1 else f"within {t:g} m, {r:g} deg"
            rows.append((label, f"{100 * self.recall[key]:.1f} %"))
        rows.append(("wrong poses (> 0.5 m or 5 deg)",
                     f"{self.wrong_count} = {100 * self.wrong_fraction:.1f} %"))
        if self.within_3sigma_fraction is not None:
            med = self.nees_median
            rows.append(("position NEES median", f"{med:.2f}" if math.isfinite(med) else "inf"))
            rows.append(("within 3 sigma (NEES <= 14.2)", f"{100 * self.within_3sigma_fraction:.1f} %"))
        else:
            rows.append(("covariance honesty", "n/a (no covariances)"))
        width = max(len(k) for k, _ in rows)
        vwidth = max(len(v) for _, v in rows)
        rule = "-" * (width + 3 + vwidth)
        return "\n".join([rule] + [f"{k:<{width}} | {v:>{vwidth}}" for k, v in rows] + [rule])


def evaluate_localization(estimates: Mapping[str, Pose | None],
                          ground_truth: Mapping[str, Pose],
                          covariances: Mapping[str, np.ndarray] | None = None,
                          reasons: Mapping[str, str] | None = None) -> LocalizationMetrics:
    """Score ``estimates`` against ``ground_truth`` (both name → cam_from_world).

    Every ground-truth name is a query. A name missing from ``estimates`` or mapped to ``None``
    counts as not localized (infinite translation and rotation error). Estimates for names without
    ground truth are ignored (logged). ``covariances`` (name → published 6×6 or 3×3 position
    covariance) enables the NEES figures; ``reasons`` (name → why not localized) go to ``per_query``.
    """
    if not ground_truth:
        raise InputError("no ground-truth poses to evaluate against")
    extra = [n for n in estimates if n not in ground_truth]
    if extra:
        log.warning("%d estimates have no ground truth and are ignored (e.g. %s)", len(extra), extra[0])
    errors = []
    for name, gt in ground_truth.items():
        est = estimates.get(name)
        if est is None:
            errors.append((name, math.inf, math.inf))
        else:
            errors.append((name, *pose_error(est, gt)))
    et = np.array([e[1] for e in errors])
    er = np.array([e[2] for e in errors])
    recall = {recall_key(t, r): float(np.mean((et <= t) & (er <= r))) for t, r in THRESHOLDS}
    wrong = sum(is_wrong_pose(t, r) for _, t, r in errors)
    nees: dict[str, float] = {}
    if covariances is not None:
        for name, gt in ground_truth.items():
            est = estimates.get(name)
            if est is not None and covariances.get(name) is not None:
                nees[name] = position_nees(est, gt, covariances[name])
    vals = np.array(list(nees.values()), dtype=np.float64)
    return LocalizationMetrics(
        num_queries=len(errors),
        localized_fraction=float(np.mean(np.isfinite(et))),
        median_translation_m=float(np.median(et)),
        median_rotation_deg=float(np.median(er)),
        recall=recall,
        errors=tuple(errors),
        wrong_count=int(wrong),
        wrong_fraction=float(wrong / len(errors)),
        nees=nees,
        nees_median=float(np.median(vals)) if vals.size else None,
        within_3sigma_fraction=float(np.mean(vals <= NEES_3SIGMA)) if vals.size else None,
        reasons={n: str(r) for n, r in (reasons or {}).items() if n in ground_truth},
    )


# --------------------------------------------------------------------------- relative pose


def _angle_between_deg(a: np.ndarray, b: np.ndarray) -> float:
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    cross = np.linalg.norm(np.cross(a, b)) / (na * nb)
    dot = float(np.dot(a, b)) / (na * nb)
    return math.degrees(math.atan2(cross, dot))


def relative_pose_error(R_est: np.ndarray | None, t_est: np.ndarray | None,
                        R_gt: np.ndarray, t_gt: np.ndarray) -> tuple[float, float]:
    """(rotation error deg, translation-direction error deg) of an estimated relative pose.

    The translation error is the angle between ``t_est`` and ``t_gt`` folded to ``min(a, 180 − a)``
    (SuperGlue). A failed estimate (``None``, non-finite or zero translation) gives ``(inf, inf)``.
    When the ground-truth translation is (numerically) zero the direction is undefined and its error
    is 0 (LoFTR's convention).
    """
    if R_est is None or t_est is None:
        return math.inf, math.inf
    R_est = np.asarray(R_est, dtype=np.float64).reshape(3, 3)
    t_est = np.asarray(t_est, dtype=np.float64).reshape(3)
    R_gt = np.asarray(R_gt, dtype=np.float64).reshape(3, 3)
    t_gt = np.asarray(t_gt, dtype=np.float64).reshape(3)
    if not (np.all(np.isfinite(R_est)) and np.all(np.isfinite(t_est))):
        return math.inf, math.inf
    err_R = rotation_angle_deg(R_est.T @ R_gt)
    if np.linalg.norm(t_gt) < 1e-12:
        return err_R, 0.0
    if np.linalg.norm(t_est) < 1e-12:
        return math.inf, math.inf
    a = _angle_between_deg(t_est, t_gt)
    return err_R, min(a, 180.0 - a)


def pose_auc(errors: Sequence[float], thresholds: Sequence[float] = (5, 10, 20)) -> dict[str, float]:
    """Area under the cumulative error curve up to each threshold, normalised, in % (SuperGlue/LoFTR).

    The curve goes through (0, 0) and (e_i, i/n) for the sorted errors and is integrated with the
    trapezoid rule up to the threshold, where it is held flat. ``inf``/``nan`` errors (failures)
    count in ``n`` but never enter the curve. Keys are ``f"{threshold:g}"``.
    """
    e = np.asarray(list(errors), dtype=np.float64)
    if e.size == 0:
        raise InputError("pose_auc needs at least one error")
    e = np.where(np.isnan(e), np.inf, e)
    e = np.sort(e)
    recall = np.arange(1, e.size + 1) / e.size
    e = np.r_[0.0, e]
    recall = np.r_[0.0, recall]
    out = {}
    for t in thresholds:
        last = int(np.searchsorted(e, t))
        r = np.r_[recall[:last], recall[last - 1]]
        x = np.r_[e[:last], t]
        out[f"{t:g}"] = float(100.0 * np.sum((x[1:] - x[:-1]) * (r[1:] + r[:-1]) / 2.0) / t)
    return out


# --------------------------------------------------------------------------- CLI


def _dump_json(path: str | Path, obj: dict) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=2, allow_nan=False) + "\n")


def cli_evaluate(args) -> int:
    """``semcond evaluate RESULTS DATASET [--frames SEL] [--json OUT]``."""
    import sys

    from .datasets import load_dataset
    from .results_io import covariance_path, failures_path, read_covariances, read_failures, read_results

    estimates = read_results(args.results)
    cov_file = getattr(args, "covariance", None) or covariance_path(args.results)
    covariances = read_covariances(cov_file) if Path(cov_file).is_file() else None
    if getattr(args, "covariance", None) and covariances is None:
        raise DatasetError(f"covariance file {cov_file} does not exist")
    reasons = read_failures(failures_path(args.results)) if failures_path(args.results).is_file() else None
    dataset = load_dataset(args.dataset, args.frames)
    gt = {im.name: im.cam_from_world for im in dataset.images if im.cam_from_world is not None}
    if not gt:
        raise DatasetError(f"dataset {args.dataset!r} (frames {args.frames!r}) has no ground-truth poses")
    if estimates and not any(n in gt for n in estimates):
        raise DatasetError(
            f"none of the {len(estimates)} names in {args.results} are images of {args.dataset!r} "
            f"(frames {args.frames!r}): e.g. {next(iter(estimates))!r} vs {next(iter(gt))!r}; "
            "check the dataset and --frames used for localization")
    metrics = evaluate_localization(estimates, gt, covariances, reasons)
    sys.stdout.write(metrics.format_table() + "\n")
    if args.json:
        out = metrics.to_json()
        out["results"] = str(args.results)
        out["dataset"] = str(args.dataset)
        out["frames"] = str(args.frames)
        _dump_json(args.json, out)
        log.info("wrote %s", args.json)
    return 0
