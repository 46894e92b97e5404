"""Cost model of a distributed map build, fitted to ``semcond bench mapping`` measurements.

    T(N, W) = startup
            + N·s_img  + N·p_img / W          (extraction: driver-serial + worker-parallel, per image)
            + P·s_pair + P·p_pair / W         (matching + verification, per pair; P = N·pairs_per_image)
            + N·r_img                         (driver: COLMAP database + triangulation, assumed linear in N)
            + q·N²                            (driver: retrieval top-k over N global descriptors, chunked GEMM)

``s_*`` are what the driver does alone per item (store the result in the HDF5 cache, submit and collect
the task: measured directly), ``p_*`` the work a worker does (measured single-worker stage time per item
minus ``s_*``). The model is additive (the driver's serial work is not assumed to overlap the workers'),
so it is pessimistic where the driver pipelines. It is checked on the measured runs with more workers
(held out from the fit) before it is extrapolated.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass


@dataclass(frozen=True)
class CostModel:
    startup_s: float          # Ray connection + workers loading the method
    s_img: float              # s, driver-serial per image
    p_img: float              # s, worker time per image
    s_pair: float             # s, driver-serial per pair
    p_pair: float             # s, worker time per pair
    r_img: float              # s, driver database + reconstruction per image
    q: float                  # s per N² (top-k retrieval)
    pairs_per_image: float

    def stages(self, n: int, w: int) -> dict[str, float]:
        p = n * self.pairs_per_image
        return {"startup": self.startup_s,
                "extract": n * (self.s_img + self.p_img / w),
                "match": p * (self.s_pair + self.p_pair / w),
                "driver": n * self.r_img + self.q * n * n}

    def total(self, n: int, w: int, distributed_only: bool = False) -> float:
        st = self.stages(n, w)
        return st["extract"] + st["match"] if distributed_only else sum(st.values())

    def speedup(self, n: int, w: int, distributed_only: bool = False) -> float:
        return self.total(n, 1, distributed_only) / self.total(n, w, distributed_only)

    def to_dict(self) -> dict:
        return asdict(self)


def fit(n: int, pairs: int, extract_s_w1: float, match_s_w1: float, s_img: float, s_pair: float,
        driver_s: float, topk_s_at: tuple[int, float], startup_s: float) -> CostModel:
    """The model from one single-worker run of ``n`` images / ``pairs`` pairs and the driver-side
    micro-measurements (``topk_s_at`` = (N, seconds) of a top-k retrieval)."""
    n_topk, t_topk = topk_s_at
    return CostModel(startup_s=startup_s, s_img=s_img, p_img=max(extract_s_w1 / n - s_img, 0.0),
                     s_pair=s_pair, p_pair=max(match_s_w1 / max(pairs, 1) - s_pair, 0.0),
                     r_img=driver_s / n, q=t_topk / (n_topk * n_topk), pairs_per_image=pairs / n)
