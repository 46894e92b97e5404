"""Cost model of a distributed map build, fitted to ``semcond bench mapping`` measurements.

    T(N, W) = startup
            + N·s_img  + N·p_img / W          (extraction: driver-serial + worker-parallel, per image)
            + P·s_pair + P·p_pair / W         (matching + verification, per pair; P = N·pairs_per_image)
            + N·r_db                          (driver: COLMAP database import + 3D point ids into features.h5, serial)
            + N·r_tri                         (driver: triangulation / SfM in pycolmap, assumed linear in N)
            + q·N²                            (driver: retrieval top-k over N global descriptors, chunked GEMM)

``s_*`` are what the driver does alone per item, measured directly as the driver process's CPU seconds
during the stage of a 1-worker build divided by the items (storing results in the HDF5 caches,
deserialising them, submitting tasks, Ray's own threads); ``p_*`` the worker's CPU seconds per item in
that build (load-independent: what a dedicated core spends). The model is additive (the driver's serial
work is not assumed to overlap the workers'), so it is pessimistic where the driver pipelines. The
headline figure is the speed-up of the **distributed stages with their serial driver work**
(extraction + matching + database import); triangulation and top-k run on the driver alone and are
reported separately (whole build).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

DISTRIBUTED = ("extract", "match", "database")


@dataclass(frozen=True)
class CostModel:
    startup_s: float          # Ray connection + workers loading the method
    s_img: float              # s, driver-serial per image
    p_img: float              # s, worker time per image
    s_pair: float             # s, driver-serial per pair
    p_pair: float             # s, worker time per pair
    r_db: float               # s, driver COLMAP database import + point ids write-back per image
    r_tri: float              # s, driver triangulation / reconstruction per image
    q: float                  # s per N² (top-k retrieval)
    pairs_per_image: float

    def stages(self, n: int, w: int) -> dict[str, float]:
        p = n * self.pairs_per_image
        return {"startup": self.startup_s,
                "extract": n * (self.s_img + self.p_img / w),
                "match": p * (self.s_pair + self.p_pair / w),
                "database": n * self.r_db,
                "triangulation": n * self.r_tri,
                "topk": self.q * n * n}

    def total(self, n: int, w: int, distributed_only: bool = False) -> float:
        """Seconds for the whole build, or (``distributed_only``) for extraction + matching + database import."""
        st = self.stages(n, w)
        return sum(st[k] for k in DISTRIBUTED) if distributed_only else sum(st.values())

    def speedup(self, n: int, w: int, distributed_only: bool = False) -> float:
        return self.total(n, 1, distributed_only) / self.total(n, w, distributed_only)

    def serial_fraction(self, n: int, distributed_only: bool = True) -> float:
        """Share of the 1-worker time that no worker count shortens (Amdahl's s)."""
        return 1.0 - (n * (self.p_img + self.pairs_per_image * self.p_pair)) / self.total(n, 1, distributed_only)

    def to_dict(self) -> dict:
        return asdict(self)


def fit(n: int, pairs: int, driver_cpu_extract_s: float, driver_cpu_match_s: float, worker_cpu_extract_s: float,
        worker_cpu_match_s: float, database_s: float, reconstruct_s: float, topk_s_at: tuple[int, float],
        startup_s: float) -> CostModel:
    """The model from one single-worker build of ``n`` images / ``pairs`` pairs: the driver's and the
    worker's CPU seconds per stage, the database and reconstruction stage times (driver only) and a top-k
    retrieval timing ``topk_s_at`` = (N, seconds)."""
    n_topk, t_topk = topk_s_at
    return CostModel(startup_s=startup_s, s_img=driver_cpu_extract_s / n, p_img=worker_cpu_extract_s / n,
                     s_pair=driver_cpu_match_s / max(pairs, 1), p_pair=worker_cpu_match_s / max(pairs, 1),
                     r_db=database_s / n, r_tri=reconstruct_s / n, q=t_topk / (n_topk * n_topk),
                     pairs_per_image=pairs / n)
