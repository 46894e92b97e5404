"""The Ray executor: map workers (actors that each load the method once) on a Ray cluster or on a
private local Ray instance.

* Extraction: batches of ``PosedImage`` go to the workers, which read the image files themselves (on a
  cluster every node must see the dataset at the same path) and send features back; the driver stores
  them in ``features.h5`` as they arrive, so an interrupted build keeps what was done.
* Matching + verification: chunks of pairs (:func:`~.base.chunk_pairs`); the features a chunk needs are
  put in the object store once (an LRU of references) and passed as task arguments, so a worker fetches
  each image's descriptors once per chunk, not once per pair.
* Faults: a worker that dies is restarted (it reloads the method) and its tasks are retried, up to
  ``max_retries`` times; after that the build stops with one error line.

``ray`` is imported only when this executor is built, so ``semcond`` and the ROS node start without it.
The dashboard and usage statistics are off for a local instance.
"""
from __future__ import annotations

import logging
import os
from collections import OrderedDict
from typing import Any, Callable, Iterable, Iterator, Sequence

from ..errors import InputError, MapError, SemcondError
from ..types import Features
from .base import ExecutorConfig, ExtractionResult, PairChunk, PairResult, ProgressHook
from .work import MapWorker, VerifyContext

log = logging.getLogger(__name__)


def import_ray():
    """``ray``, or a one-line error saying how to install it."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    try:
        import ray
    except ImportError:
        raise InputError("--executor ray needs the 'ray' package (pip install ray==2.60.0; `make setup` "
                         "installs it)") from None
    return ray


def _unwrap(ray, err: Exception) -> Exception:
    """A Ray error as the semcond error a user can act on (one line)."""
    cause = getattr(err, "cause", None)
    if isinstance(cause, SemcondError):
        return cause
    first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
    if isinstance(err, ray.exceptions.RayActorError):
        return MapError(f"a Ray map worker died and could not be restarted ({first})")
    return MapError(f"a Ray map task failed: {type(cause or err).__name__}: {first}")


class RayExecutor:
    name = "ray"

    def __init__(self, config: ExecutorConfig = ExecutorConfig(name="ray"),
                 on_progress: ProgressHook | None = None) -> None:
        self.config = config
        self.on_progress = on_progress
        self.ray = import_ray()
        self._started_here = False
        self._workers: list[Any] = []
        self._settings_key: tuple | None = None
        self._extracted: dict[str, Any] = {}   # image name → object ref of its ExtractionResult (last extract)
        self._connect()

    # ------------------------------------------------------------------ cluster
    def _connect(self) -> None:
        ray, cfg = self.ray, self.config
        if ray.is_initialized():
            return
        kwargs: dict[str, Any] = dict(log_to_driver=False, configure_logging=True, logging_level=logging.WARNING)
        if cfg.address:
            kwargs["address"] = cfg.address
        else:
            workers = cfg.workers or max(1, (os.cpu_count() or 1) // max(cfg.cpus_per_worker, 1))
            kwargs.update(num_cpus=workers * max(cfg.cpus_per_worker, 1), include_dashboard=False,
                          num_gpus=int(round(workers * cfg.gpus_per_worker)) if cfg.gpus_per_worker else None)
            if cfg.temp_dir:
                kwargs["_temp_dir"] = str(cfg.temp_dir)
            kwargs["_system_config"] = {"worker_niceness": int(cfg.worker_niceness)}
            self._started_here = True
        try:
            ray.init(**kwargs)
        except Exception as err:  # ConnectionError, ValueError, RuntimeError, Ray's start-up timeout (a bare Exception)
            where = cfg.address or "a local instance"
            raise MapError(f"cannot start or reach Ray at {where}: {str(err).strip().splitlines()[0]}") from None
        log.info("Ray: %s (%s CPUs, %s GPUs)", cfg.address or "local instance",
                 ray.cluster_resources().get("CPU", 0), ray.cluster_resources().get("GPU", 0))

    def num_workers(self) -> int:
        cfg = self.config
        if cfg.workers:
            return int(cfg.workers)
        cpus = int(self.ray.cluster_resources().get("CPU", 1))
        return max(1, cpus // max(cfg.cpus_per_worker, 1))

    def workers(self, settings) -> list[Any]:
        """The map workers for ``settings`` (started on first use; each loads the method once)."""
        key = tuple(sorted(settings.to_dict().items(), key=lambda kv: kv[0]))
        if self._workers and key == self._settings_key:
            return self._workers
        self._kill_workers()
        cfg = self.config
        res = self.ray.cluster_resources()
        n = self.num_workers()
        if n * cfg.cpus_per_worker > res.get("CPU", 0) or n * cfg.gpus_per_worker > res.get("GPU", 0) + 1e-9:
            raise MapError(f"{n} Ray workers with {cfg.cpus_per_worker} CPU(s) and {cfg.gpus_per_worker:g} GPU(s) "
                           f"each do not fit the cluster ({res.get('CPU', 0):g} CPUs, {res.get('GPU', 0):g} GPUs); "
                           "lower --workers")
        actor = self.ray.remote(MapWorker).options(
            num_cpus=cfg.cpus_per_worker, num_gpus=cfg.gpus_per_worker or 0,
            max_restarts=cfg.max_retries, max_task_retries=cfg.max_retries)
        self._workers = [actor.remote(settings.to_dict(), cfg.device, cfg.precision, cfg.cpus_per_worker)
                         for _ in range(n)]
        self._settings_key = key
        try:
            pids = self.ray.get([w.pid.remote() for w in self._workers])
        except self.ray.exceptions.RayError as err:
            raise _unwrap(self.ray, err) from None
        log.info("Ray: %d map workers ready (pids %s)", len(pids), pids)
        return self._workers

    def worker_pids(self) -> list[int]:
        return self.ray.get([w.pid.remote() for w in self._workers])

    def _kill_workers(self) -> None:
        self._extracted.clear()
        for w in self._workers:
            self.ray.kill(w)
        self._workers = []

    def close(self) -> None:
        if not self.ray.is_initialized():
            return
        self._kill_workers()
        if self._started_here:
            self.ray.shutdown()

    # ------------------------------------------------------------------ scheduling
    def _run(self, workers: list[Any], tasks: Iterable[Any], submit: Callable[[Any, Any], list[Any]],
             stage: str) -> Iterator[list[Any]]:
        """Submit ``tasks`` to ``workers`` (at most ``inflight_per_worker`` each; ``submit`` returns the task's
        object refs, all sealed together when it finishes), yield each task's results as they come."""
        ray = self.ray
        pending = iter(tasks)
        inflight: dict[Any, tuple[Any, list[Any]]] = {}
        load = {id(w): 0 for w in workers}
        done = 0

        def fill() -> None:
            for w in sorted(workers, key=lambda w: load[id(w)]):
                while load[id(w)] < max(self.config.inflight_per_worker, 1):
                    task = next(pending, None)
                    if task is None:
                        return
                    refs = submit(w, task)
                    inflight[refs[0]] = (w, refs)
                    load[id(w)] += 1

        fill()
        while inflight:
            ready, _ = ray.wait(list(inflight), num_returns=1)
            w, refs = inflight.pop(ready[0])
            load[id(w)] -= 1
            try:
                result = ray.get(refs)
            except ray.exceptions.RayError as err:
                for r in inflight:
                    try:
                        ray.cancel(r, force=False)
                    except (ray.exceptions.RayError, ValueError, TypeError):  # already finished or not cancellable
                        pass
                raise _unwrap(ray, err) from None
            fill()
            done += 1
            yield result, refs
            if self.on_progress:
                self.on_progress(stage, done)

    # ------------------------------------------------------------------ stages
    def extract(self, images: Sequence, method, settings) -> Iterator[ExtractionResult]:
        """Each image is its own task return (``num_returns``): the driver keeps the references, so that the
        matching stage passes them on instead of reading the features back and putting them again."""
        workers = self.workers(settings)
        self._extracted.clear()
        b = max(int(self.config.extract_batch), 1)
        batches = (list(images[k:k + b]) for k in range(0, len(images), b))

        def submit(w, batch):
            refs = w.extract.options(num_returns=len(batch)).remote(batch)
            return refs if isinstance(refs, list) else [refs]

        for results, refs in self._run(workers, batches, submit, "extract"):
            for res, r in zip(results, refs):
                if res.error is None:
                    self._extracted[res.name] = r
                yield res

    def match(self, chunks: Sequence[PairChunk], feature_source: Callable[[int], Features], method, settings,
              context: VerifyContext, names: Sequence[str] | None = None) -> Iterator[list[PairResult]]:
        """``names`` (dataset order): images extracted by this executor's last :meth:`extract` are taken from the
        object store as they are; the others (cached in ``features.h5`` by an earlier run) are read with
        ``feature_source`` and put there once (an LRU of references)."""
        workers = self.workers(settings)
        refs: OrderedDict[int, Any] = OrderedDict()
        cache_size = max(int(getattr(context.config, "feature_cache_size", 256)), 2)
        extracted = self._extracted if names is not None else {}

        def ref(k: int):
            r = extracted.get(names[k]) if extracted else None
            if r is not None:
                return r
            r = refs.get(k)
            if r is None:
                r = refs[k] = self.ray.put(feature_source(k))
                if len(refs) > cache_size:
                    refs.popitem(last=False)  # in-flight tasks keep their own references
            else:
                refs.move_to_end(k)
            return r

        def submit(w, chunk: PairChunk):
            return [w.match.remote(chunk, context.subset(chunk.images), *[ref(k) for k in chunk.images])]

        try:
            for results, _ in self._run(workers, chunks, submit, "match"):
                yield results[0]
        finally:
            self._extracted.clear()  # frees the object store
