"""The features.h5 writer thread: batches, everything queued written on close, a write error re-raised."""
from __future__ import annotations

import numpy as np
import pytest

from semcond_core.feature_writer import FeatureWriter
from semcond_core.mapbundle import FeatureStore
from semcond_core.types import Features


def _f(n: int) -> Features:
    rng = np.random.default_rng(n)
    return Features(rng.random((n, 2)).astype(np.float32), rng.random(n).astype(np.float32),
                    rng.random((n, 8)).astype(np.float16), rng.random((n, 4)).astype(np.float16), (64, 48),
                    rng.random(6).astype(np.float32))


class CountingStore:
    """A real FeatureStore that records the size of every batch it is given."""

    def __init__(self, path) -> None:
        self.store, self.batches = FeatureStore(path, "a"), []

    def put_many(self, items) -> None:
        items = list(items)
        self.batches.append(len(items))
        self.store.put_many(items)


@pytest.mark.parametrize("threaded", [True, False])
def test_writer_batches_and_writes_everything_on_close(tmp_path, threaded):
    cs = CountingStore(tmp_path / "f.h5")
    with FeatureWriter(cs, batch=4, interval_s=3600.0, threaded=threaded) as w:
        for k in range(1, 11):
            w.put(f"{k}.png", _f(k))
    assert cs.batches == [4, 4, 2] and w.written == 10
    assert sorted(cs.store.names()) == sorted(f"{k}.png" for k in range(1, 11))
    assert np.array_equal(cs.store.get("7.png").desc_texture, _f(7).desc_texture.astype(np.float32))
    cs.store.close()


def test_writer_error_reaches_the_caller(tmp_path):
    store = FeatureStore(tmp_path / "f.h5", "a")
    store.close()                                  # writing to a closed file fails inside the thread
    with pytest.raises(Exception) as direct:       # (h5py's error, as the caller's own write would get it)
        store.put_many([("a.png", _f(3))])
    w = FeatureWriter(store, batch=1, interval_s=3600.0, threaded=True)
    w.put("a.png", _f(3))
    with pytest.raises(direct.type) as raised:
        w.close()
    assert str(raised.value) == str(direct.value)
