"""The ``semcond`` command. Subcommand handlers live next to the code they drive and are imported
lazily (``module:function``), so ``semcond --help`` is instant and a broken optional part cannot
break the others. Every handler takes the parsed ``argparse.Namespace`` and returns an exit code.
A :class:`~semcond_core.errors.SemcondError` (or a missing file) becomes one line on stderr, exit 2;
so does any other exception (last-resort handler: ``semcond -v`` adds the traceback).
"""
from __future__ import annotations

import argparse
import importlib
import logging
import sys
from typing import Callable, Sequence

from .errors import SemcondError
from .output_paths import BAG, DIRECTORY, FILE, REPLACED, RESULTS, check_outputs

log = logging.getLogger("semcond")

FRAMES_HELP = "frame selection: all | even | odd | train | test | every=K"
METHODS = ("conditioned", "xfeat-mnn", "lighterglue", "sift")


def _handler(target: str) -> Callable[[argparse.Namespace], int]:
    def run(args: argparse.Namespace) -> int:
        module, func = target.split(":")
        return getattr(importlib.import_module(module), func)(args)
    return run


def _add_extraction_args(p: argparse.ArgumentParser, method: bool = True) -> None:
    if method:
        p.add_argument("--method", choices=METHODS, default="conditioned",
                       help="feature/matching method (default: conditioned)")
    p.add_argument("--max-keypoints", type=int, default=2048, help="keypoints per image (default 2048)")
    p.add_argument("--semantic", default="efficientnet_lite0",
                   help="semantic backbone: efficientnet_lite0 (default) | dinov2_vits14")
    p.add_argument("--semantic-weights", default=None,
                   help="local path (or URL, downloaded only because you asked) of backbone weights, e.g. DINOv2")
    p.add_argument("--checkpoint", default=None, help="reasoning checkpoint (default: the packaged one when shipped, else the weight-free variant)")
    p.add_argument("--no-reasoning", action="store_true",
                   help="conditioned method without the learned reasoning module (raw descriptors)")
    p.add_argument("--min-score", default="auto",
                   help="conditioned matching: keep mutual pairs with C_f >= this; auto (default) = the "
                        "checkpoint's calibrated value, none = plain mutual nearest neighbours")
    p.add_argument("--device", default="auto", help="cpu | cuda | auto (default)")
    p.add_argument("--precision", default="fp32", choices=("fp32", "bf16", "fp16"))


def add_pose_topic_args(p: argparse.ArgumentParser, title: str) -> None:
    """``--pose-topic`` and its options (:func:`semcond_core.datasets.bag_poses.pose_source_from_args`)."""
    g = p.add_argument_group(title)
    g.add_argument("--pose-topic", default=None, metavar="TOPIC",
                   help="read the images' poses from this PoseStamped / PoseWithCovarianceStamped / TransformStamped / "
                        "Odometry topic (motion capture, odometry), interpolated at each image stamp, instead of "
                        "/ground_truth/pose at the same stamps")
    g.add_argument("--pose-time-offset", type=float, default=0.0, metavar="S",
                   help="pose clock minus image clock in seconds (default 0)")
    g.add_argument("--max-pose-gap", type=float, default=0.1, metavar="S",
                   help="no pose for an image between samples further apart than this (default 0.1 s)")
    g.add_argument("--pose-frame", default=None, metavar="FRAME",
                   help="the frame the topic's poses are of, for PoseStamped / PoseWithCovarianceStamped (no "
                        "child_frame_id); with /tf_static it gives the camera's mount")
    g.add_argument("--body-from-camera", default=None, metavar="'X Y Z QX QY QZ QW'",
                   help="the camera (the images' frame) in the tracked body, static_transform_publisher's order; "
                        "default: the bag's /tf_static, identity when the topic tracks the images' frame")


def add_executor_args(p: argparse.ArgumentParser) -> None:
    """``--executor local|ray [--ray-address ADDR] [--workers N]`` (see :mod:`semcond_core.executors`)."""
    p.add_argument("--executor", choices=("local", "ray"), default="local",
                   help="where extraction and pair matching run: local (this process, default) | ray")
    p.add_argument("--ray-address", default=None,
                   help="ray: a running cluster (HOST:PORT, auto, ray://HOST:10001); default: start a local instance")
    p.add_argument("--workers", type=int, default=0,
                   help="ray: map workers, each loading the method once (default: one per CPU of the cluster)")
    p.add_argument("--cpus-per-worker", type=int, default=1,
                   help="ray: CPUs each worker reserves = its torch threads (default 1; CPU features are "
                        "bit-identical to a local build run with the same number of threads)")
    p.add_argument("--gpus-per-worker", type=float, default=0.0, help="ray: GPUs each worker reserves (default 0)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="semcond", description="semcond: semantically conditioned local features for visual localization (maps, localization, ROS 2 replay, benchmarks).")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    # map build
    p_map = sub.add_parser("map", help="map bundles").add_subparsers(dest="map_command", required=True)
    p = p_map.add_parser("build", help="build a map bundle from a dataset (known poses → triangulation, else SfM)")
    p.add_argument("dataset", help="KIND:PATH, e.g. synthetic:demo, 7scenes:ROOT/SCENE, strecha:DIR, colmap:DIR, bag:PATH")
    p.add_argument("--out", required=True, help="output map directory")
    p.add_argument("--frames", default="all", help=FRAMES_HELP)
    p.add_argument("--pairs", default="auto", help="pair selection: auto | all | retrieval=K | sequential=K")
    p.add_argument("--camera-model", default="SIMPLE_RADIAL", choices=("SIMPLE_RADIAL", "RADIAL"),
                   help="model of intrinsics estimated by SfM (images without intrinsics.txt/calibration)")
    p.add_argument("--camera-per-image", action="store_true",
                   help="estimate one camera per image (default: one per image size)")
    p.add_argument("--intrinsics", default=None, metavar="FILE",
                   help="the camera's calibration for every image, kept fixed (intrinsics.txt 'fx fy cx cy W H', a "
                        "COLMAP cameras.txt line or a ROS CameraInfo YAML); default: the dataset's, else estimated")
    _add_extraction_args(p)
    add_pose_topic_args(p, "poses from a bag topic (DATASET = bag:PATH): motion capture or odometry")
    add_executor_args(p)
    p.set_defaults(func=_handler("semcond_core.mapping:cli_map_build"), outputs=(("out", "--out", DIRECTORY),))
    p = p_map.add_parser("align", help="move an SfM map into the frame of known poses (similarity)")
    p.add_argument("map", help="map directory (rewritten in place)")
    p.add_argument("--to", required=True, help="KIND:PATH with poses of (some of) the map's images, same names")
    p.add_argument("--frames", default="all", help=FRAMES_HELP)
    p.add_argument("--refine", action="store_true",
                   help="then hold the known poses fixed and re-fit the estimated intrinsics (principal point "
                        "included) and the points to them: for exact poses (ground truth, motion capture)")
    p.add_argument("--refine-model", default=None, choices=("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL",
                                                            "OPENCV"),
                   help="with --refine: refit the estimated cameras as this model (default: the map's own); "
                        "PINHOLE frees fx and fy, which only many exact poses determine (README, Accuracy)")
    p.add_argument("--camera", default=None, metavar="FILE",
                   help="with --refine: the camera's own calibration (intrinsics.txt 'fx fy cx cy W H', a COLMAP "
                        "cameras.txt line or a ROS CameraInfo YAML) replaces the map's estimated camera; the points "
                        "are re-triangulated under the known poses")
    add_pose_topic_args(p, "poses from a bag topic (--to bag:PATH): motion capture or odometry")
    p.set_defaults(func=_handler("semcond_core.alignment:cli_map_align"))

    p = sub.add_parser("localize", help="localize dataset frames against a map; writes hloc results")
    p.add_argument("map", help="map directory")
    p.add_argument("dataset", help="KIND:PATH")
    p.add_argument("--frames", default="all", help=FRAMES_HELP)
    p.add_argument("--results", required=True, help="output file: name qw qx qy qz tx ty tz (cam_from_world)")
    p.add_argument("--max-keypoints", type=int, default=None, help="default: the map's setting")
    p.add_argument("--retrieval-k", type=int, default=10)
    p.add_argument("--ransac-max-error", type=float, default=12.0)
    p.add_argument("--min-inliers", type=int, default=30)
    p.add_argument("--device", default="auto")
    p.add_argument("--precision", default="fp32", choices=("fp32", "bf16", "fp16"))
    p.add_argument("--semantic-precision", default="auto", choices=("auto", "fp32", "bf16"),
                   help="semantic backbone on OpenVINO: auto = bf16 on CPUs with native bf16 (AMX/AVX512-BF16)")
    p.set_defaults(func=_handler("semcond_core.localization:cli_localize"), outputs=(("results", "--results", RESULTS),))

    p = sub.add_parser("evaluate", help="7Scenes-style table of an hloc results file against ground truth")
    p.add_argument("results", help="hloc results file")
    p.add_argument("dataset", help="KIND:PATH with ground-truth poses")
    p.add_argument("--frames", default="all", help=FRAMES_HELP)
    p.add_argument("--json", default=None, help="write metrics JSON here")
    p.add_argument("--covariance", default=None,
                   help="published covariances (default: RESULTS.cov when `semcond localize` wrote one)")
    p.set_defaults(func=_handler("semcond_core.evaluation:cli_evaluate"), outputs=(("json", "--json", FILE),))

    p_bag = sub.add_parser("bag", help="ROS 2 bags").add_subparsers(dest="bag_command", required=True)
    p = p_bag.add_parser("write", help="write Image + CameraInfo + ground-truth PoseStamped to a bag")
    p.add_argument("dataset", help="KIND:PATH")
    p.add_argument("--out", required=True, help="bag path (.mcap default; a name ending in .db3 writes sqlite3)")
    p.add_argument("--frames", default="all", help=FRAMES_HELP)
    p.add_argument("--rate", type=float, default=10.0, help="frame rate of the stamps (Hz)")
    p.set_defaults(func=_handler("semcond_ros.bag:cli_bag_write"), outputs=(("out", "--out", BAG),))
    p = p_bag.add_parser("eval", help="run the localizer node on a bag replay and score it")
    p.add_argument("bag", help="bag path")
    p.add_argument("--map", required=True, help="map directory")
    p.add_argument("--json", default=None)
    p.add_argument("--plot", default=None, help="PNG: top view of ground truth vs estimates + error CDF")
    p.add_argument("--rate", default="ack", help="replay pacing: ack (wait for the node) | recorded | HZ")
    p.add_argument("--timeout", type=float, default=30.0, help="seconds to wait for one answer in ack mode")
    p.add_argument("--max-keypoints", type=int, default=None)
    p.add_argument("--no-gate", action="store_true",
                   help="node without the motion gate (frames of a bag that are not a continuous trajectory)")
    add_pose_topic_args(p, "ground truth from a pose topic of BAG (motion capture, odometry) instead of "
                           "/ground_truth/pose")
    p.set_defaults(func=_handler("semcond_ros.replay:cli_bag_eval"),
                   outputs=(("json", "--json", FILE), ("plot", "--plot", FILE)))

    p = sub.add_parser("pairs", help="relative pose AUC on image pairs (SuperGlue/LoFTR pairs format)")
    p.add_argument("pairs_file")
    p.add_argument("images_dir")
    p.add_argument("--resize", default=None, help="WxH, e.g. 640x480 (K is scaled accordingly)")
    p.add_argument("--json", default=None)
    _add_extraction_args(p)
    p.set_defaults(func=_handler("semcond_core.pairs:cli_pairs"), outputs=(("json", "--json", FILE),))

    p = sub.add_parser("train", help="train the reasoning module from a YAML config")
    p.add_argument("config")
    p.add_argument("--resume", action="store_true", help="resume from the last periodic checkpoint")
    p.set_defaults(func=_handler("semcond_core.training.train:cli_train"))

    p = sub.add_parser("export", help="re-save a trained reasoning checkpoint for shipping (float16 by default)")
    p.add_argument("checkpoint", help="a checkpoint written by `semcond train`, e.g. OUT/checkpoint_best.pt")
    p.add_argument("dst")
    p.add_argument("--fp32", action="store_true", help="keep float32 weights")
    p.set_defaults(func=_handler("semcond_core.checkpoint:cli_export"), outputs=(("dst", "DST", REPLACED),))

    p = sub.add_parser("bench", help="benchmarks (JSON + optional PNG)")
    p.add_argument("which", choices=("matching", "latency", "sfm", "pairs", "position-bias", "hostile",
                                     "sfm-accuracy", "mapping", "overlap"))
    p.add_argument("--json", required=True)
    p.add_argument("--plot", default=None)
    p.add_argument("--quick", action="store_true", help="fewer repetitions (smoke run)")
    p.add_argument("--device", default="cpu", help="latency / matching: cpu (default) or cuda[:N]")
    p.add_argument("--checkpoint", default=None, help="pairs: reasoning checkpoint to evaluate (default: packaged)")
    p.add_argument("--max-keypoints", type=int, default=None,
                   help="pairs: keypoints per image (default 2048); sfm-accuracy: (default 1024)")
    p.add_argument("--executor", choices=("local", "ray"), default="local",
                   help="mapping: local only, or local + Ray with 1..--workers workers on a local Ray instance")
    p.add_argument("--workers", type=int, default=2, help="mapping: most Ray workers to measure (default 2)")
    p.add_argument("--scenes", default=None, help="sfm-accuracy: comma-separated scene names (default: all)")
    p.add_argument("--work", default=None, help="sfm-accuracy: folder for the maps (kept; a finished map is re-scored)")
    p.add_argument("--no-localize", dest="localize", action="store_false",
                   help="sfm-accuracy: skip the localization comparison")
    p.set_defaults(func=_handler("benchmarks.cli:cli_bench"),
                   outputs=(("json", "--json", FILE), ("plot", "--plot", FILE), ("work", "--work", DIRECTORY)))

    p = sub.add_parser("demo", help="synthetic scene → map → localizer node → bag replay → error table")
    p.add_argument("--out", default="out/demo")
    p.add_argument("--scene", default="synthetic:demo", help="dataset for the demo (default synthetic:demo)")
    p.set_defaults(func=_handler("semcond_ros.demo:cli_demo"), outputs=(("out", "--out", DIRECTORY),))
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from .omp_wait import prefer_passive_wait

    prefer_passive_wait()              # before any command imports torch / numba (semcond_core.omp_wait)
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    try:
        check_outputs(args, getattr(args, "outputs", ()))  # before any work: a bad output path lost all of it
        return int(args.func(args) or 0)
    except SemcondError as err:
        one_line = "; ".join(line.strip() for line in str(err).splitlines() if line.strip())
        print(f"semcond: error: {one_line}", file=sys.stderr)
        return 2
    except FileNotFoundError as err:
        print(f"semcond: error: file not found: {err.filename or err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("semcond: interrupted", file=sys.stderr)
        return 130
    except Exception as err:  # last resort: one line, the traceback only when asked for
        return report_unexpected(err, args.verbose)


def report_unexpected(err: BaseException, verbose: bool) -> int:
    """An exception nothing else handled: one line on stderr (plus the traceback with ``-v``), exit 2."""
    if verbose:
        log.error("unexpected error", exc_info=err)
    one_line = " ".join(str(err).split()) or "(no message)"
    hint = "" if verbose else " (rerun with `semcond -v ...` for the traceback)"
    print(f"semcond: error: unexpected {type(err).__name__}: {one_line[:500]}{hint}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
