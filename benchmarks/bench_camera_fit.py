"""The camera-fit check (semcond_core.focal_check), measured: queries localized with their camera's focal length
scaled by each ``--scales`` factor, with the check on (the default) and off, on the same extracted features.

``python -m benchmarks.bench_camera_fit --map MAPDIR --dataset DATASET [--frames SEL] [--queries N]
[--scales 0.7,0.92,1,1.05,1.15,1.46] --json OUT``

Per scale and variant: localized count, errors (m / deg), position NEES and the share within 3σ of what is
published, the refusal reasons, and with the check the inliers' fitted focal length. Variants: ``check`` (the
default: the check, and the covariance with the focal length's uncertainty), ``check_exact_covariance`` (the check,
the covariance taking the focal length as exact: session 12), ``no_check`` (neither: session 11). A wrong focal
length that is published is a pose off by the error it causes; only an inflated covariance can say so.
"""
from __future__ import annotations

import argparse
import json
import logging
import re
from dataclasses import replace
from pathlib import Path

import numpy as np

from semcond_core.evaluation import NEES_3SIGMA
from semcond_core.focal_check import FocalCheckConfig, with_focal_scale

from .common import load_average

log = logging.getLogger(__name__)

FITTED = re.compile(r"focal length at (\d+) px")


def _record(res, gt) -> dict:
    from semcond_core.evaluation import pose_error, position_nees

    if not res.success:
        m = FITTED.search(res.reason)
        return {"localized": False, "reason": res.reason.split(":", 1)[0],
                "fitted_focal_px": float(m.group(1)) if m else None}
    dt, dr = pose_error(res.pose, gt)
    return {"localized": True, "error_m": dt, "error_deg": dr,
            "nees": position_nees(res.pose, gt, res.covariance[:3, :3]) if res.covariance is not None else None}


def _summary(rows: list[dict]) -> dict:
    ok = [r for r in rows if r["localized"]]
    errs = [r["error_m"] for r in ok]
    fitted = [r["fitted_focal_px"] for r in rows if r.get("fitted_focal_px")]
    return {"queries": len(rows), "localized": len(ok),
            "error_m_min_max": [min(errs), max(errs)] if errs else None,
            "nees_median": float(np.median([r["nees"] for r in ok if r["nees"] is not None])) if ok else None,
            "within_3sigma": float(np.mean([r["nees"] <= NEES_3SIGMA for r in ok if r["nees"] is not None])) if ok
            else None,
            "refusals": sorted({r["reason"] for r in rows if not r["localized"]}),
            "fitted_focal_px_min_max": [min(fitted), max(fitted)] if fitted else None}


def run(args) -> dict:
    from semcond_core.datasets import load_dataset
    from semcond_core.localization import Localizer, LocalizerConfig
    from semcond_core.verification import VerificationConfig

    on = Localizer.from_map(args.map, LocalizerConfig())
    variants = {"check": on}
    for name, focal in (("check_exact_covariance", FocalCheckConfig(prior_sigma=None)),
                        ("no_check", FocalCheckConfig(max_deviation=None, prior_sigma=None))):
        variants[name] = Localizer(on.bundle, on.method, replace(on.config, verification=VerificationConfig(focal=focal)))
    images = load_dataset(args.dataset, args.frames).images
    images = images[:: max(1, len(images) // args.queries)][: args.queries]
    scales = [float(s) for s in args.scales.split(",")]
    rows: dict[str, dict[str, list]] = {f"{s:g}": {v: [] for v in variants} for s in scales}
    load0 = load_average()
    for im in images:
        feats = on.extract(im.load_image())
        for s in scales:
            cam = with_focal_scale(im.camera, s)
            for name, loc in variants.items():
                rows[f"{s:g}"][name].append({"name": im.name, **_record(loc.localize_features(feats, cam),
                                                                         im.cam_from_world)})
    out = {"benchmark": "camera_fit", "map": str(args.map), "dataset": args.dataset, "frames": args.frames,
           "queries": len(images), "focal_check": FocalCheckConfig().__dict__,
           "load_average": [load0, load_average()],
           "by_scale": {k: {v: {"summary": _summary(r), "per_query": r} for v, r in d.items()} for k, d in rows.items()}}
    for k, d in out["by_scale"].items():
        log.info("focal x%s: %s", k, " | ".join(f"{v} {r['summary']}" for v, r in d.items()))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--map", required=True)
    p.add_argument("--dataset", required=True)
    p.add_argument("--frames", default="test")
    p.add_argument("--queries", type=int, default=6)
    p.add_argument("--scales", default="0.7,0.92,1,1.05,1.15,1.46")
    p.add_argument("--json", required=True)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    out = run(args)
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
