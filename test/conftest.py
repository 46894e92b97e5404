"""Shared fixtures: the read-only shared data folder and a small generated synthetic scene."""
from __future__ import annotations

import os
from pathlib import Path

import pytest


def shared_data_dir() -> Path:
    env = os.environ.get("SEMCOND_SHARED_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """Path of ../shared/data (or $SEMCOND_SHARED_DATA); skips the test when it is absent."""
    p = shared_data_dir()
    if not p.is_dir():
        pytest.skip(f"shared data folder {p} not found (real Strecha/7-Scenes samples; "
                    "set SEMCOND_SHARED_DATA to point at it)")
    return p


@pytest.fixture(scope="session")
def synthetic_cache(tmp_path_factory) -> Path:
    """A session-private $SEMCOND_CACHE-style folder (the synthetic scenes live in its ``synthetic/``)."""
    return tmp_path_factory.mktemp("semcond_cache")


@pytest.fixture(scope="session")
def synthetic_small(synthetic_cache):
    """(train, test) Datasets of the ``synthetic:small`` scene (20 mapping + 10 test frames, 640×480),
    generated once per session into a temporary cache."""
    from semcond_core.datasets.synthetic import load_synthetic

    cache = synthetic_cache / "synthetic"
    return load_synthetic("small", "train", cache=cache), load_synthetic("small", "test", cache=cache)
