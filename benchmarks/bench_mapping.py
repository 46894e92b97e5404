"""Map building throughput, local vs Ray, and a cost model for large maps.

``semcond bench mapping --executor local|ray [--workers W] --json OUT [--plot PNG] [--quick]`` builds
the same synthetic scene (:data:`NUM_IMAGES` posed images, 640×480; ``--quick``: 320×240) into fresh
map folders:

* ``local``: the default executor (this process, :data:`THREADS` torch threads);
* with ``--executor ray``: also Ray with 1 … W workers (default W = 2; each worker 1 CPU / 1 thread) on
  one local Ray instance (on this machine run it inside ``unshare -n``, see the README).

Per run: images/s of extraction and pairs/s of matching + verification (stage wall times of
:class:`~semcond_core.mapping.MapBuildReport`), worker start-up, the map's counts, peak RSS of the driver
and of each worker. Because the machine may be shared, the worker-count scaling of extraction is also
measured in alternating rounds (W = 1, 2, 1, 2, … on the same images; median of the per-round ratios).
Ray overheads: the round trip of a no-op task (one at a time and pipelined over the
workers), putting/getting one image's features in the object store, and the driver's per-item cache
writes. From those, :mod:`benchmarks.mapping_model` fits a cost model on the 1-worker run, checks it on
the runs with more workers, and predicts 10k / 100k images on W workers. Nothing here asserts a time.
"""
from __future__ import annotations

import argparse
import logging
import os
import shutil
import statistics
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import load_average, machine_info, passive_omp_wait, peak_rss_mb, save_figure, set_threads, write_json
from benchmarks.mapping_model import fit

log = logging.getLogger(__name__)

NUM_IMAGES = 200
THREADS = 2
PAIRS = "sequential=5"
MAX_KEYPOINTS = 1024
PREDICT_N = (10_000, 100_000)
PREDICT_W = (1, 2, 4, 8, 16, 32, 64, 128)
TOPK_N = 10_000
SCALING_ROUNDS = 4
SCALING_IMAGES = 24


def _median_ms(fn, repeats: int, clock=time.perf_counter) -> float:
    """Median milliseconds of ``fn`` on ``clock`` (``time.process_time``: the CPU this process spends,
    whatever the load)."""
    ts = []
    for _ in range(repeats):
        t0 = clock()
        fn()
        ts.append((clock() - t0) * 1e3)
    return statistics.median(ts)


def _vm_hwm_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return round(float(line.split()[1]) / 1024, 1)
    except OSError:
        return None
    return None


def scene(quick: bool):
    from semcond_core.datasets.sevenscenes import load_7scenes
    from semcond_core.datasets.synthetic import SyntheticConfig, ensure_synthetic

    w, h = (320, 240) if quick else (640, 480)
    root = ensure_synthetic(f"bench-mapping-{NUM_IMAGES}-{w}x{h}",
                            SyntheticConfig(seed=11, n_map=NUM_IMAGES, n_test=0, width=w, height=h))
    return load_7scenes(root, "all", kind="synthetic"), f"{w}x{h}"


class CpuSpans:
    """An executor wrapper that measures, per stage (``extract`` / ``match``), the CPU seconds of the
    driver's main thread (``driver_cpu_s``: storing results in the HDF5 caches, deserialising them,
    submitting tasks — the driver's serial work), of the whole driver process (``driver_process_cpu_s``:
    also Ray's background threads, which run beside the main thread), the workers' CPU seconds and the wall
    time from the stage's first request to its last result."""

    def __init__(self, inner) -> None:
        self.inner, self.name, self.config = inner, inner.name, inner.config
        self.spans: dict[str, dict[str, float]] = {}

    def _pids(self) -> list[int]:
        return list(self.inner.worker_pids()) if hasattr(self.inner, "worker_pids") and \
            getattr(self.inner, "_workers", None) else []

    def _span(self, stage: str, gen_fn):
        pids = self._pids()
        c0, p0, t0 = time.thread_time(), time.process_time(), time.perf_counter()
        w0 = {p: proc_cpu_s(p) for p in pids}
        try:
            yield from gen_fn()
        finally:
            pids_after = self._pids()
            w1 = {p: proc_cpu_s(p) for p in pids_after}
            worker = sum((w1[p] or 0.0) - (w0.get(p) or 0.0) for p in pids_after)  # a restarted worker counts from 0
            self.spans[stage] = {"driver_cpu_s": round(time.thread_time() - c0, 4),
                                 "driver_process_cpu_s": round(time.process_time() - p0, 4),
                                 "worker_cpu_s": round(worker, 4), "wall_s": round(time.perf_counter() - t0, 4)}

    def extract(self, images, method, settings):
        if hasattr(self.inner, "workers"):
            self.inner.workers(settings)  # start-up is not part of the stage
        return self._span("extract", lambda: self.inner.extract(images, method, settings))

    def match(self, chunks, feature_source, method, settings, context, **kw):
        return self._span("match", lambda: self.inner.match(chunks, feature_source, method, settings, context, **kw))

    def close(self) -> None:
        self.inner.close()


def one_build(dataset, settings, method, executor, out: Path) -> dict[str, Any]:
    from semcond_core.mapping import MapBuildConfig, build_map

    spans = CpuSpans(executor)
    load0 = load_average()
    t0 = time.perf_counter()
    report = build_map(dataset, out, method, MapBuildConfig(settings=settings, pairs=PAIRS, progress=False), spans)
    wall = time.perf_counter() - t0
    t = report.timings_s
    return {"load_before": load0, "load_after": load_average(), "wall_s": round(wall, 3),
            "stages_s": {k: round(v, 4) for k, v in t.items()}, "cpu_s": spans.spans,
            "images_per_s": round(report.num_images / t["extract"], 3),
            "pairs_per_s": round(report.num_pairs / t["match"], 3),
            "num_images": report.num_images, "num_pairs": report.num_pairs,
            "num_registered": report.num_registered, "num_points": report.num_points,
            "num_verified_pairs": report.num_verified_pairs}


def legacy_put(store, name: str, features) -> None:
    """How ``FeatureStore.put`` wrote one image before the batched path (h5py's high-level
    ``create_dataset``, float32 → float16 on the driver, one flush per image): the "before" of the
    driver's per-image cost, measured in the same run as the new path."""
    from semcond_core.mapbundle import _key

    images = store._images
    key = _key(name)
    if key in images:
        del images[key]
    g = images.create_group(key)
    n = len(features)
    g.create_dataset("keypoints", data=np.asarray(features.keypoints, np.float32).reshape(n, 2))
    g.create_dataset("scores", data=np.asarray(features.scores, np.float32).reshape(n))
    g.create_dataset("desc_texture", data=np.asarray(features.desc_texture, np.float16).reshape(n, -1))
    g.create_dataset("desc_semantic", data=np.asarray(features.desc_semantic, np.float16).reshape(n, -1))
    g.create_dataset("point3D_ids", data=np.full(n, -1, np.int64))
    g.create_dataset("global_descriptor", data=np.asarray(features.global_descriptor, np.float32).ravel())
    g.attrs["name"] = name
    g.attrs["image_size"] = np.asarray(features.image_size, np.int64)
    g.attrs["complete"] = True
    store.flush()


def driver_costs(dataset, built: Path, tmp: Path) -> dict[str, Any]:
    """What the driver does alone per item, as CPU ms (medians; records taken from the map built in
    ``built``): one image's features into ``features.h5`` the old way (:func:`legacy_put` from float32
    descriptors) and the new way (``put_many`` of a batch of float16 storage-form features), reading one
    image's features back, one pair's matches + geometry into / out of ``pairs.h5``, one image's 3D point
    ids into ``features.h5`` at the end."""
    import h5py

    from semcond_core.executors import ExecutorConfig
    from semcond_core.executors.work import compute_form, storage_form
    from semcond_core.mapbundle import FEATURES, FeatureStore
    from semcond_core.pairstore import PAIRS_FILE, PairStore

    cpu = time.process_time
    names = [im.name for im in dataset.images]
    with FeatureStore(built / FEATURES) as store:
        feats = store.get(names[0])
        get_feats_ms = _median_ms(lambda: store.get(names[1]), 30, cpu)
    with FeatureStore(built / FEATURES, "a") as store:  # the driver's last per-image step (after triangulation)
        ids = store.point3D_ids(names[0])
        point_ids_ms = _median_ms(lambda: store.set_point3D_ids(names[0], ids), 30, cpu)
    stored = storage_form(feats)
    batch = ExecutorConfig().store_batch
    tmp.mkdir(parents=True, exist_ok=True)
    counter = iter(range(10 ** 9))
    with FeatureStore(tmp / "legacy.h5", "a") as s:
        legacy_ms = _median_ms(lambda: legacy_put(s, f"{next(counter)}.png", compute_form(feats)), 30, cpu)
    with FeatureStore(tmp / FEATURES, "a") as s:
        batched_ms = _median_ms(lambda: s.put_many([(f"{next(counter)}.png", stored) for _ in range(batch)]), 8,
                                cpu) / batch
    with h5py.File(built / PAIRS_FILE, "r") as f:
        ctx = str(f.attrs["context_sha"])
    with PairStore(built / PAIRS_FILE, ctx) as ps:
        recs = [(names[i], names[i + 1], *ps.get(names[i], names[i + 1])) for i in range(32)]
    with PairStore(tmp / PAIRS_FILE, "bench") as ps:
        pair_ms = _median_ms(lambda: ps.put_many(recs), 5, cpu) / len(recs)
    with PairStore(tmp / PAIRS_FILE, "bench") as ps:
        get_ms = _median_ms(lambda: [ps.get(a, b) for a, b, _, _ in recs], 5, cpu) / len(recs)
    return {"features": feats, "store_put_legacy_ms": legacy_ms, "store_put_batched_ms": batched_ms,
            "store_batch": batch, "pair_put_ms": pair_ms, "pair_get_ms": get_ms, "store_get_ms": get_feats_ms,
            "point_ids_ms": point_ids_ms}


def ray_overheads(executor, settings, features) -> dict[str, float]:
    ray = executor.ray
    workers = executor.workers(settings)
    single = _median_ms(lambda: ray.get(workers[0].pid.remote()), 30)
    n = 200
    t0 = time.perf_counter()
    ray.get([workers[k % len(workers)].pid.remote() for k in range(n)])
    pipelined = (time.perf_counter() - t0) * 1e3 / n
    put = _median_ms(lambda: ray.put(features), 20)
    ref = ray.put(features)
    get = _median_ms(lambda: ray.get(ref), 20)
    return {"noop_roundtrip_ms": round(single, 3), "noop_pipelined_ms_per_task": round(pipelined, 3),
            "put_features_ms": round(put, 3), "get_features_ms": round(get, 3)}


def proc_cpu_s(pid: int) -> float | None:
    """CPU seconds (user + system, all threads) a process has used so far (None: gone / no /proc)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def proc_nice(pid: int) -> int | None:
    try:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[16])
    except (OSError, IndexError, ValueError):
        return None


def system_busy_s() -> float | None:
    """CPU seconds all cores of this machine have been busy since boot (/proc/stat; None: no /proc)."""
    try:
        f = [int(v) for v in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    except (OSError, ValueError):
        return None
    idle = f[3] + (f[4] if len(f) > 4 else 0)  # idle + iowait
    return (sum(f[:8]) - idle) / os.sysconf("SC_CLK_TCK")


def interleaved_scaling(executors: dict[int, Any], images: list, method, settings, rounds: int,
                        per_round: int) -> dict[str, Any]:
    """Extraction images/s of each worker count, measured in alternating rounds (W = 1, 2, …, then again)
    on the same images, so that a neighbour's load on a shared machine hits every W alike; the ratio to
    W = 1 is taken round by round and its median reported. Also per round: the workers' CPU seconds per
    image (process user + system time) and their CPU utilisation (CPU s / wall s per worker): a worker
    count that scales has the same CPU s per image as one worker, and utilisation < 1 means the worker
    waited for a core (load), not that the work grew. ``other_cores_busy``: cores kept busy by everything
    else on the machine during the round (system busy time minus the workers' and this driver's, per wall
    second: Ray's own daemons and the neighbours), ``driver_cores_busy`` this driver's share."""
    per: dict[int, list[float]] = {w: [] for w in executors}
    cpu_per_image: dict[int, list[float]] = {w: [] for w in executors}
    util: dict[int, list[float]] = {w: [] for w in executors}
    others: dict[int, list[float]] = {w: [] for w in executors}
    driver: dict[int, list[float]] = {w: [] for w in executors}
    loads = []
    for r in range(rounds):
        batch = images[(r * per_round) % len(images):][:per_round]
        loads.append(load_average())
        for w, ex in executors.items():
            pids = ex.worker_pids()
            c0 = [proc_cpu_s(p) for p in pids]
            b0, d0 = system_busy_s(), proc_cpu_s(os.getpid())
            t0 = time.perf_counter()
            n = sum(1 for res in ex.extract(batch, method, settings) if res.error is None)
            wall = time.perf_counter() - t0
            c1 = [proc_cpu_s(p) for p in pids]
            b1, d1 = system_busy_s(), proc_cpu_s(os.getpid())
            per[w].append(n / wall)
            if None not in c0 + c1:
                used = [b - a for a, b in zip(c0, c1)]
                cpu_per_image[w].append(sum(used) / max(n, 1))
                util[w].append(sum(used) / (wall * len(used)))
                if None not in (b0, b1, d0, d1):
                    driver[w].append((d1 - d0) / wall)
                    others[w].append(max(b1 - b0 - sum(used) - (d1 - d0), 0.0) / wall)
    ratios = {w: [a / b for a, b in zip(per[w], per[1])] for w in per if w != 1}

    def med(d: dict[int, list[float]]) -> dict[str, float | None]:
        return {str(w): round(statistics.median(v), 4) if v else None for w, v in d.items()}

    return {"rounds": rounds, "images_per_round": per_round, "load_per_round": loads,
            "images_per_s": {str(w): [round(v, 3) for v in vs] for w, vs in per.items()},
            "ratio_to_1_worker": {str(w): [round(v, 3) for v in vs] for w, vs in ratios.items()},
            "median_ratio_to_1_worker": {str(w): round(statistics.median(vs), 3) for w, vs in ratios.items()},
            "worker_cpu_s_per_image": {str(w): [round(v, 4) for v in vs] for w, vs in cpu_per_image.items()},
            "median_worker_cpu_s_per_image": med(cpu_per_image),
            "worker_cpu_utilisation": {str(w): [round(v, 3) for v in vs] for w, vs in util.items()},
            "median_worker_cpu_utilisation": med(util),
            "other_cores_busy": {str(w): [round(v, 3) for v in vs] for w, vs in others.items()},
            "median_other_cores_busy": med(others),
            "driver_cores_busy": {str(w): [round(v, 3) for v in vs] for w, vs in driver.items()},
            "worker_nice": {str(w): [proc_nice(p) for p in ex.worker_pids()] for w, ex in executors.items()}}


def topk_cost(dim: int, n: int) -> dict[str, float]:
    from semcond_core.retrieval import topk_neighbours

    x = np.random.default_rng(0).standard_normal((n, dim)).astype(np.float32)
    t0 = time.perf_counter()
    topk_neighbours(x, 5)
    return {"n": n, "dim": dim, "seconds": round(time.perf_counter() - t0, 3)}


def run_benchmark(executor_name: str, max_workers: int, quick: bool, tmp: Path) -> dict[str, Any]:
    from semcond_core.executors import ExecutorConfig, build_executor
    from semcond_core.mapbundle import MethodSettings

    dataset, size = scene(quick)
    kp = 512 if quick else MAX_KEYPOINTS
    settings = MethodSettings(name="conditioned", max_keypoints=kp, reasoning=False)
    method = settings.build(device="cpu")
    runs: dict[str, dict[str, Any]] = {}
    log.info("local build of %d images", len(dataset))
    local = build_executor(ExecutorConfig())
    runs["local"] = one_build(dataset, settings, method, local, tmp / "local")
    runs["local"]["driver_peak_rss_mb"] = round(peak_rss_mb(), 1)
    overheads: dict[str, Any] = {}
    scaling: dict[str, Any] = {}
    if executor_name == "ray":
        # one local instance with room (logical CPUs) for the actors of every worker count at once
        ray_tmp = tempfile.mkdtemp(prefix="ray", dir="/tmp")  # Ray's socket paths must stay < 108 bytes
        base = build_executor(ExecutorConfig(name="ray", workers=max_workers * (max_workers + 1) // 2, device="cpu",
                                             temp_dir=ray_tmp))
        executors: dict[int, Any] = {}
        try:
            for w in range(1, max_workers + 1):
                ex = executors[w] = build_executor(ExecutorConfig(name="ray", workers=w, device="cpu"))
                t0 = time.perf_counter()
                ex.workers(settings)
                startup = time.perf_counter() - t0
                log.info("ray build with %d worker(s)", w)
                r = one_build(dataset, settings, method, ex, tmp / f"ray{w}")
                r["startup_s"] = round(startup, 3)
                r["worker_peak_rss_mb"] = [_vm_hwm_mb(p) for p in ex.worker_pids()]
                r["driver_peak_rss_mb"] = round(peak_rss_mb(), 1)
                runs[f"ray{w}"] = r
            log.info("interleaved extraction rounds, W = %s", list(executors))
            scaling = interleaved_scaling(executors, list(dataset.images), method, settings, rounds=SCALING_ROUNDS,
                                          per_round=SCALING_IMAGES)
            overheads = ray_overheads(executors[max_workers], settings,
                                      driver_costs(dataset, tmp / "local", tmp / "costs")["features"])
        finally:
            for ex in executors.values():
                ex.close()
            base.close()
            shutil.rmtree(ray_tmp, ignore_errors=True)
    costs = driver_costs(dataset, tmp / "local", tmp / "costs")
    gdim = len(costs["features"].global_descriptor)
    payload: dict[str, Any] = {
        "benchmark": "mapping", "executor": executor_name, "image_size": size, "max_keypoints": kp,
        "pairs": PAIRS, "method": "conditioned (no reasoning), cpu", "local_threads": THREADS,
        "ray_threads_per_worker": 1, "runs": runs,
        "driver": {k: round(costs[k], 4) for k in ("store_put_legacy_ms", "store_put_batched_ms", "store_batch",
                                                   "store_get_ms", "pair_put_ms", "pair_get_ms", "point_ids_ms")},
        "ray_overheads": overheads, "extraction_scaling_interleaved": scaling, "topk": topk_cost(gdim, 2000 if quick else TOPK_N)}
    payload.update(analyse(payload))
    return payload


def analyse(p: dict[str, Any]) -> dict[str, Any]:
    from semcond_core.executors import ExecutorConfig

    runs = p["runs"]
    out: dict[str, Any] = {"ratios": {}}
    for k, r in runs.items():
        if k != "local":
            out["ratios"][f"{k}_vs_local"] = {
                "extract_images_per_s": round(r["images_per_s"] / runs["local"]["images_per_s"], 3),
                "match_pairs_per_s": round(r["pairs_per_s"] / runs["local"]["pairs_per_s"], 3)}
    ws = sorted(int(k[3:]) for k in runs if k.startswith("ray"))
    for w in ws[1:]:
        out["ratios"][f"ray{w}_vs_ray1"] = {
            "extract_images_per_s": round(runs[f"ray{w}"]["images_per_s"] / runs["ray1"]["images_per_s"], 3),
            "match_pairs_per_s": round(runs[f"ray{w}"]["pairs_per_s"] / runs["ray1"]["pairs_per_s"], 3)}
    if not ws:
        return out
    r1, ov, dr = runs["ray1"], p["ray_overheads"], p["driver"]
    n, pairs = r1["num_images"], r1["num_pairs"]
    st, cpu = r1["stages_s"], r1["cpu_s"]
    model = fit(n, pairs, cpu["extract"]["driver_cpu_s"], cpu["match"]["driver_cpu_s"], cpu["extract"]["worker_cpu_s"],
                cpu["match"]["worker_cpu_s"], st["database"] + n * dr.get("point_ids_ms", 0.0) / 1e3, st["reconstruct"],
                (p["topk"]["n"], p["topk"]["seconds"]), r1["startup_s"])
    # the same model with the driver's main-thread work per item as it was before (estimated from this run's
    # micro-measurements): the old per-image HDF5 write on the main thread, every image of a matching chunk read
    # back from features.h5 and put in the object store again, every pair read back from pairs.h5
    chunk = ExecutorConfig().chunk_pairs
    imgs_per_chunk = chunk / pairs * n + 5  # a chunk of sequential=5 pairs: ~chunk/5 query images + 5 partners
    before = replace(model, s_img=model.s_img + dr["store_put_legacy_ms"] / 1e3,
                     s_pair=model.s_pair + (dr["pair_get_ms"] + (dr["store_get_ms"] + ov["put_features_ms"])
                                            * imgs_per_chunk / chunk) / 1e3)
    # the features.h5 writer thread (batched writes beside the main thread) keeps up while W < this
    writer_max_workers = model.p_img / max(dr["store_put_batched_ms"] / 1e3, 1e-9)
    check = {}
    for w in ws:
        pred = model.stages(n, w)
        meas, mc = runs[f"ray{w}"]["stages_s"], runs[f"ray{w}"]["cpu_s"]
        check[f"ray{w}"] = {"extract_predicted_s": round(pred["extract"], 2), "extract_measured_s": meas["extract"],
                            "match_predicted_s": round(pred["match"], 2), "match_measured_s": meas["match"],
                            "worker_cores_used_extract": round(mc["extract"]["worker_cpu_s"] / mc["extract"]["wall_s"], 3),
                            "worker_cores_used_match": round(mc["match"]["worker_cpu_s"] / mc["match"]["wall_s"], 3)}
    pred: dict[str, Any] = {}
    for big in PREDICT_N:
        pred[str(big)] = {str(w): {"total_h": round(model.total(big, w) / 3600, 3),
                                   "speedup": round(model.speedup(big, w), 2),
                                   "efficiency": round(model.speedup(big, w) / w, 3),
                                   "distributed_stages_h": round(model.total(big, w, True) / 3600, 3),
                                   "distributed_speedup": round(model.speedup(big, w, True), 2),
                                   "distributed_efficiency": round(model.speedup(big, w, True) / w, 3)}
                          for w in PREDICT_W}
    headline = {str(big): {"distributed_speedup_w32": round(model.speedup(big, 32, True), 2),
                           "distributed_efficiency_w32": round(model.speedup(big, 32, True) / 32, 3),
                           "before_distributed_efficiency_w32": round(before.speedup(big, 32, True) / 32, 3),
                           "whole_build_efficiency_w32": round(model.speedup(big, 32) / 32, 3),
                           "serial_fraction": round(model.serial_fraction(big), 5),
                           "before_serial_fraction": round(before.serial_fraction(big), 5)} for big in PREDICT_N}
    out["model"] = {"params": model.to_dict(), "params_before": before.to_dict(), "at_w32": headline,
                    "writer_thread_max_workers": round(writer_max_workers, 1),
                    "check_on_measured": check, "predictions": pred,
                    "assumptions": ["p_img / p_pair are worker CPU seconds per item: dedicated cores like this "
                                    "machine's (1 thread each), same image size / keypoints",
                                    "s_img / s_pair are driver CPU seconds per item in the 1-worker build, the same "
                                    "per item at any W",
                                    "driver-serial costs are additive (not overlapped with the workers)",
                                    "pairs grow linearly (sequential/retrieval K), P = N * pairs_per_image",
                                    "database import + triangulation grow linearly with N (incremental SfM would not)",
                                    "retrieval top-k grows as N^2 (measured at topk.n, one core)",
                                    "a worker's share of the object store / network is not a bottleneck"]}
    return out


def plot(payload: dict[str, Any], path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pred = payload.get("model", {}).get("predictions")
    if not pred:
        return
    fig, ax = plt.subplots(figsize=(6, 4))
    for n, rows in pred.items():
        ws = [int(w) for w in rows]
        ax.plot(ws, [rows[str(w)]["distributed_speedup"] for w in ws], "o-", label=f"N={int(n):,} extract+match+database")
        ax.plot(ws, [rows[str(w)]["speedup"] for w in ws], "s--", label=f"N={int(n):,} whole build")
    ws = [int(w) for w in next(iter(pred.values()))]
    ax.plot(ws, [0.8 * w for w in ws], "k:", label="0.8·W")
    runs = payload["runs"]
    mw = sorted(int(k[3:]) for k in runs if k.startswith("ray"))
    ax.plot(mw, [runs[f"ray{w}"]["images_per_s"] / runs["ray1"]["images_per_s"] for w in mw], "r*", ms=12,
            label="measured extraction (200 images)")
    ax.set_xscale("log", base=2)
    ax.set_yscale("log", base=2)
    ax.set_xlabel("workers W")
    ax.set_ylabel("speed-up vs 1 worker")
    ax.set_title("map building on Ray: cost model")
    ax.legend(fontsize=7)
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    save_figure(fig, path)


def run(args: argparse.Namespace) -> int:
    omp = passive_omp_wait()
    set_threads(THREADS)
    executor = getattr(args, "executor", "local") or "local"
    workers = int(getattr(args, "workers", 0) or 2)
    with tempfile.TemporaryDirectory(prefix="semcond-bench-mapping-") as tmp:
        payload = run_benchmark(executor, workers, bool(getattr(args, "quick", False)), Path(tmp))
    payload["openmp"] = omp
    payload["quick"] = bool(getattr(args, "quick", False))
    payload["machine"] = machine_info()
    write_json(args.json, payload)
    if getattr(args, "plot", None):
        plot(payload, args.plot)
    for k, r in payload["runs"].items():
        log.info("%s: extract %.2f images/s, match %.1f pairs/s (load %s)", k, r["images_per_s"], r["pairs_per_s"],
                 r["load_before"])
    return 0
