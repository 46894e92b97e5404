"""semcond_core.solve_pool: the verifier's threads give back results in the caller's order, and with one
thread nothing runs until it is read (the sequential path)."""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from semcond_core.solve_pool import SolvePool


def _slow_square(x: int, delay: float) -> tuple[int, str]:
    time.sleep(delay)
    return x * x, threading.current_thread().name


def test_results_come_back_in_submission_order_from_the_pool_threads():
    pool = SolvePool(2)
    try:
        # the first submitted finishes last: the results must still be read in submission order
        pending = [pool.submit(_slow_square, i, d) for i, d in enumerate((0.05, 0.0, 0.01, 0.0))]
        values = [p.result() for p in pending]
    finally:
        pool.close()
    assert [v for v, _ in values] == [0, 1, 4, 9]
    assert values[0][1].startswith("semcond-verify")     # the others may be taken by the waiting caller


def test_a_waiting_caller_computes_the_jobs_no_thread_has_started():
    """Both pool threads are busy: reading a queued job computes it in the caller's thread at once, and waiting
    for a running job first takes the queued ones; every value is the function's, read in any order."""
    pool = SolvePool(2)
    gate = threading.Event()
    try:
        busy = [pool.submit(lambda i=i: (gate.wait(5), i, threading.current_thread().name)[1:]) for i in range(2)]
        queued = [pool.submit(_slow_square, i, 0.0) for i in range(2, 5)]
        me = threading.current_thread().name
        assert queued[1].result() == (9, me)              # not started: computed here, not after the busy ones
        threading.Timer(0.2, gate.set).start()
        assert busy[0].result()[0] == 0                    # while it runs, the queued jobs are taken here
        assert [q.result() for q in queued] == [(4, me), (9, me), (16, me)]
        assert busy[1].result()[0] == 1 and busy[1].result()[1].startswith("semcond-verify")
    finally:
        gate.set()
        pool.close()


def test_a_cancelled_job_never_runs_and_a_started_one_is_not_cancelled():
    pool = SolvePool(2)
    gate = threading.Event()
    calls: list[int] = []
    try:
        started = threading.Barrier(3)
        busy = [pool.submit(lambda: started.wait(5) is not None and gate.wait(5)) for _ in range(2)]
        started.wait(5)
        dropped = pool.submit(lambda: calls.append(1))
        assert dropped.cancel()
        assert not busy[0].cancel()                       # running: cannot be dropped
        gate.set()
        assert all(b.result() for b in busy)
        time.sleep(0.05)
        assert calls == []
    finally:
        gate.set()
        pool.close()


def test_one_thread_runs_nothing_until_read_and_then_in_the_callers_thread():
    calls: list[int] = []
    pool = SolvePool(1)
    pending = [pool.submit(lambda i=i: calls.append(i) or (i, threading.current_thread().name)) for i in range(3)]
    assert calls == []                                   # lazy: a refused query never pays for unread results
    assert pending[2].result() == (2, threading.current_thread().name)
    assert pending[0].result()[0] == 0 and calls == [2, 0]
    assert pending[0].result()[0] == 0 and calls == [2, 0]   # computed once


def test_pycolmap_pnp_on_the_pool_equals_the_inline_solve():
    """The group PnPs run on the pool: pycolmap must give the same pose there as in the caller's thread
    (a fixed RANSAC seed, no shared state), and run concurrently (it releases the GIL)."""
    pycolmap = pytest.importorskip("pycolmap")
    rng = np.random.default_rng(3)
    cam = pycolmap.Camera(model="PINHOLE", width=640, height=480, params=[500.0, 500.0, 320.0, 240.0])
    xyz = rng.uniform(-1, 1, (800, 3)) + [0.0, 0.0, 5.0]
    uv = xyz[:, :2] / xyz[:, 2:] * 500.0 + [320.0, 240.0]
    uv[:500] = rng.uniform(0, 480, (500, 2))             # 62 % outliers: RANSAC has to work
    opts = pycolmap.AbsolutePoseEstimationOptions()
    opts.ransac.random_seed = 0
    solve = lambda: pycolmap.estimate_absolute_pose(uv, xyz, cam, opts)["cam_from_world"].matrix()  # noqa: E731
    inline = solve()
    pool = SolvePool(2)
    try:
        out = [p.result() for p in [pool.submit(solve) for _ in range(6)]]
    finally:
        pool.close()
    for m in out:
        np.testing.assert_array_equal(m, inline)


def test_an_error_of_a_job_taken_by_the_caller_is_raised_where_that_job_is_read():
    pool = SolvePool(2)
    gate = threading.Event()
    try:
        started = threading.Barrier(3)
        busy = [pool.submit(lambda i=i: started.wait(5) is not None and gate.wait(5) and i) for i in range(2)]
        started.wait(5)
        failing = pool.submit(lambda: 1 // 0)
        threading.Timer(0.2, gate.set).start()
        assert busy[0].result() == 0                      # takes the failing job meanwhile: no error here
        with pytest.raises(ZeroDivisionError):
            failing.result()
        with pytest.raises(ZeroDivisionError):             # and again on every read
            failing.result()
    finally:
        gate.set()
        pool.close()
