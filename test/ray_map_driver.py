"""Driver for the Ray map-building tests, run by test_ray_mapping.py inside a private network
namespace (``unshare -n``: loopback only, so Ray cannot listen on or reach any other address).

``python ray_map_driver.py SCENE_ROOT OUT_DIR MAX_KEYPOINTS PAIRS`` builds, on one local Ray
instance with 2 workers:

1. ``OUT/ray``: a map during which one worker is SIGKILLed after the first extraction result and
   another after the first matching chunk (both are restarted and their tasks retried);
2. ``OUT/resume``: a build interrupted after 5 extracted images, resumed, interrupted after the
   first matching chunk, resumed again.

It prints one JSON line with the reports, the pids and the network facts. (A corrupt image is tested
through the CLI.)
"""
from __future__ import annotations

import json
import os
import signal
import socket
import sys
from pathlib import Path


class Interrupt(Exception):
    pass


def main() -> int:
    scene, out, max_kp, pairs = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
    from semcond_core.datasets.sevenscenes import load_7scenes
    from semcond_core.executors import ExecutorConfig, build_executor
    from semcond_core.mapbundle import FEATURES, FeatureStore, MethodSettings
    from semcond_core.mapping import MapBuildConfig, build_map

    result: dict = {"interfaces": sorted(n for _, n in socket.if_nameindex())}
    dataset = load_7scenes(scene, "all", kind="synthetic")
    settings = MethodSettings(name="conditioned", max_keypoints=max_kp, reasoning=False)
    method = settings.build(device="cpu")
    config = MapBuildConfig(settings=settings, pairs=pairs, progress=False)
    exec_config = ExecutorConfig(name="ray", workers=2, device="cpu", extract_batch=1, chunk_pairs=4,
                                 temp_dir=os.environ.get("SEMCOND_RAY_TMP"))
    hook_state: dict = {"killed": [], "interrupt": None}

    def hook(stage: str, n: int) -> None:
        if hook_state["interrupt"] == (stage, n):
            raise Interrupt(f"{stage} {n}")
        if stage in hook_state.get("kill_at", ()) and n == 1:
            pids = executor.worker_pids()
            victim = pids[len(hook_state["killed"]) % len(pids)]
            os.kill(victim, signal.SIGKILL)
            hook_state["killed"].append(victim)

    executor = build_executor(exec_config, on_progress=hook)
    try:
        import ray

        result["node_ips"] = sorted({n["NodeManagerAddress"] for n in ray.nodes()})
        result["pids_before"] = executor.worker_pids() if executor.workers(settings) else []
        # 1. killed workers
        hook_state["kill_at"] = ("extract", "match")
        result["ray"] = build_map(dataset, out / "ray", method, config, executor).to_dict()
        result["killed"] = hook_state["killed"]
        result["pids_after"] = executor.worker_pids()
        hook_state["kill_at"] = ()
        # 2. interrupted + resumed
        runs = []
        for stop in (("extract", 5), ("match", 1), None):
            hook_state["interrupt"] = stop
            try:
                runs.append(build_map(dataset, out / "resume", method, config, executor).to_dict())
            except Interrupt as err:
                with FeatureStore(out / "resume" / FEATURES) as store:
                    runs.append({"interrupted": str(err), "cached_images": len(store)})
        result["resume"] = runs
        hook_state["interrupt"] = None
    finally:
        executor.close()
    print("RESULT " + json.dumps(result, default=str), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
