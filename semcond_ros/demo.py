"""``semcond demo``: synthetic scene → map → bag → localizer node replay → error table.

Everything runs in this process through the library, except the localizer node, which runs as a
real ROS 2 node in a subprocess (as it would on a robot). Outputs in ``--out``::

    map/              the map bundle (mapping frames, method ``conditioned``)
    test_bag/         rosbag2 (MCAP) of the test frames: Image + CameraInfo + ground-truth PoseStamped
    results.json      replay metrics (7-Scenes keys + latency, frames sent / answered / dropped)
    replay.png        top view of ground truth vs estimates + error CDFs
    results.node.log  the node's log
"""
from __future__ import annotations

import logging
import shutil
import time
from pathlib import Path

log = logging.getLogger(__name__)

DEMO_MAX_KEYPOINTS = 1024
DEMO_SEMANTIC = "efficientnet_lite0"


def _settings():
    from semcond_core.conditioned import resolve_reasoning
    from semcond_core.mapbundle import MethodSettings

    reasoning, ckpt = resolve_reasoning("xfeat", DEMO_SEMANTIC, None, None)  # best available, logged
    return MethodSettings(name="conditioned", max_keypoints=DEMO_MAX_KEYPOINTS, semantic=DEMO_SEMANTIC,
                          checkpoint=ckpt, reasoning=reasoning)


def _split(scene: str):
    """(mapping frames, test frames) of the demo dataset: its train/test split, else even/odd."""
    from semcond_core.datasets import load_dataset
    from semcond_core.errors import DatasetError

    try:
        return load_dataset(scene, "train"), load_dataset(scene, "test")
    except DatasetError as err:
        if "split" not in str(err):
            raise
        log.info("%s has no train/test split: mapping with even frames, testing with odd ones", scene)
        return load_dataset(scene, "even"), load_dataset(scene, "odd")


def run_demo(out: str | Path, scene: str = "synthetic:demo", rate: str = "ack") -> dict:
    """Run the whole demo; returns {"result": ReplayResult, "json": path, "plot": path, "timings_s": {...}}."""
    from semcond_core.mapping import MapBuildConfig, build_map

    from .bag import write_bag
    from .replay import ReplayConfig, run_replay, write_outputs

    out = Path(out).expanduser()
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    t = time.perf_counter()
    train, test = _split(scene)
    timings["scene"] = time.perf_counter() - t
    log.info("demo scene %s: %d mapping frames, %d test frames", scene, len(train), len(test))

    t = time.perf_counter()
    settings = _settings()
    method = settings.build(device="auto")
    map_dir = out / "map"
    build_map(train, map_dir, method, MapBuildConfig(settings=settings))
    del method
    timings["map_build"] = time.perf_counter() - t

    t = time.perf_counter()
    bag = out / "test_bag"
    if bag.exists():
        shutil.rmtree(bag)
    write_bag(test, bag, rate_hz=10.0)
    timings["bag_write"] = time.perf_counter() - t

    t = time.perf_counter()
    json_path, plot_path = out / "results.json", out / "replay.png"
    result = run_replay(ReplayConfig(bag=str(bag), map_dir=str(map_dir), rate=rate,
                                     node_log=str(out / "results.node.log")))
    timings["replay"] = time.perf_counter() - t
    write_outputs(result, str(json_path), str(plot_path))
    log.info("demo timings: %s", ", ".join(f"{k} {v:.0f} s" for k, v in timings.items()))
    return {"result": result, "json": json_path, "plot": plot_path, "map": map_dir, "bag": bag, "timings_s": timings}


def cli_demo(args) -> int:
    """``semcond demo --out DIR [--scene DATASET]``."""
    t0 = time.perf_counter()
    res = run_demo(args.out, args.scene)
    result = res["result"]
    print(result.format_summary())
    print(f"map:  {res['map']}\nbag:  {res['bag']}\njson: {res['json']}\nplot: {res['plot']}")
    print(f"demo finished in {time.perf_counter() - t0:.0f} s")
    if not result.ok:
        import sys

        print(f"semcond: error: {result.error}", file=sys.stderr)
        return 1
    return 0
