"""What every map-building executor shares: its settings, the results it hands back and how the
matching work is cut into chunks.

An executor runs the two embarrassingly parallel stages of :func:`semcond_core.mapping.build_map`:
feature extraction (image → :class:`~semcond_core.types.Features`) and pair matching + two-view
verification. Everything else (the feature/pair caches, the COLMAP database, triangulation / SfM)
stays on the driver.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Iterable, Iterator, Protocol, Sequence

from ..types import Features, Matches

#: progress callback: (stage, items done so far in this run) with stage "extract" or "match"
ProgressHook = Callable[[str, int], None]


@dataclass(frozen=True)
class ExecutorConfig:
    """How to run the parallel stages.

    ``name``: ``local`` (this process, today's path) or ``ray``. ``address``: a running Ray cluster
    (``HOST:PORT``, ``auto`` or ``ray://HOST:10001``); None starts a private local Ray instance with
    ``workers`` workers. ``workers``: map workers (actors; each loads the method once); 0 = one per
    ``cpus_per_worker`` CPUs of the cluster. ``device``/``precision``: how each worker builds the method.
    ``gpus_per_worker`` > 0 asks Ray for GPUs (then use ``device="cuda"`` or ``auto``).
    ``cpus_per_worker`` is also each worker's torch thread count: torch's CPU kernels round differently
    (~1e-7) with another thread count, so CPU features are bit-identical to a local build that runs with
    the same number of threads (``OMP_NUM_THREADS`` / ``torch.set_num_threads``).
    """

    name: str = "local"
    address: str | None = None
    workers: int = 0
    cpus_per_worker: int = 1
    gpus_per_worker: float = 0.0
    device: str = "auto"
    precision: str = "fp32"
    extract_batch: int = 4           # images per extraction task
    chunk_pairs: int = 64            # pairs per matching task (a chunk never splits one query image's pairs)
    inflight_per_worker: int = 2     # tasks queued per worker (keeps workers busy while results are stored)
    store_batch: int = 16            # extracted images per features.h5 write (one flush) on the driver ...
    store_interval_s: float = 2.0    # ... or fewer when this long has passed since the last write
    store_thread: bool = True        # ... written by a thread beside the driver's main thread (feature_writer.py)
    max_retries: int = 3             # restarts of a dead worker / retries of its tasks
    temp_dir: str | None = None      # Ray session directory of a local instance (default: Ray's)
    worker_niceness: int = 0         # nice value of a local instance's workers: Ray's default (15) makes them yield
                                     # to every other process, so on a shared machine they starve (measured: 2
                                     # workers 1.08x of 1 at nice 15 beside one busy core); a cluster's own setting
                                     # is `RAY_worker_niceness=0 ray start ...`


@dataclass(frozen=True)
class ExtractionResult:
    """One image's features, or the one-line reason it could not be extracted."""

    name: str
    features: Features | None
    error: str | None = None


@dataclass(frozen=True)
class PairResult:
    """Matches of one image pair (dataset indices ``i < j``) and its two-view geometry (None: not verified).

    ``geometry`` is a ``pycolmap.TwoViewGeometry`` (picklable)."""

    i: int
    j: int
    matches: Matches
    geometry: object | None


class Executor(Protocol):
    name: str
    config: ExecutorConfig

    def extract(self, images: Sequence, method, settings) -> Iterator[ExtractionResult]:
        """Features of ``images`` (``PosedImage``), in any order; ``method`` is the driver's method
        (used by the local executor), ``settings`` its ``MethodSettings`` (rebuilt on remote workers)."""
        ...

    def match(self, chunks: Sequence["PairChunk"], feature_source: Callable[[int], Features], method,
              settings, context, names: Sequence[str] | None = None) -> Iterator[list[PairResult]]:
        """Matches + verification of each chunk (one list per chunk, in any order); ``feature_source`` gives an
        image's features by dataset index (``names``: the dataset's image names, lets an executor reuse what
        its last :meth:`extract` produced)."""
        ...

    def close(self) -> None: ...


@dataclass(frozen=True)
class PairChunk:
    """A unit of matching work: pairs whose first image is one of a few query images."""

    pairs: tuple[tuple[int, int], ...]

    @property
    def images(self) -> list[int]:
        """Dataset indices the chunk needs, each once, sorted."""
        return sorted({k for p in self.pairs for k in p})


def chunk_pairs(pairs: Iterable[tuple[int, int]], max_pairs: int) -> list[PairChunk]:
    """Cut ``pairs`` (any order) into chunks of about ``max_pairs`` pairs, grouped by first image:
    all pairs of one first image land in the same chunk (in ascending order of the second), so the
    chunk's one-vs-many matching is the same computation whoever runs it."""
    by_first: dict[int, list[int]] = {}
    for i, j in sorted(pairs):
        by_first.setdefault(i, []).append(j)
    chunks: list[PairChunk] = []
    cur: list[tuple[int, int]] = []
    for i, js in by_first.items():
        if cur and len(cur) + len(js) > max(int(max_pairs), 1):
            chunks.append(PairChunk(tuple(cur)))
            cur = []
        cur.extend((i, j) for j in js)
    if cur:
        chunks.append(PairChunk(tuple(cur)))
    return chunks
