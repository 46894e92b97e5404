"""Datasets: ``KIND:PATH`` specs → :class:`Dataset` of :class:`PosedImage` frames.

Kinds (registry :data:`DATASETS`, kind → ``loader(path, frames)``):
``7scenes:ROOT/SCENE``, ``strecha:SCENE_DIR``, ``colmap:DIR``, ``folder:DIR``, ``synthetic:NAME``
(generated and cached) and ``bag:PATH`` (ROS 2 bag). Loaders are imported when first used, so a missing
optional dependency only breaks its own kind.
"""
from __future__ import annotations

import importlib
from typing import Callable

from ..errors import DatasetError, InputError
from .base import Dataset, PosedImage
from .selection import SELECTIONS, select_frames

__all__ = ["DATASETS", "Dataset", "PosedImage", "SELECTIONS", "load_dataset", "select_frames", "register_dataset"]


class _LazyLoader:
    """Callable that imports ``module:function`` on first use."""

    def __init__(self, kind: str, target: str) -> None:
        self.kind = kind
        self.target = target
        self.__doc__ = f"Load a {kind!r} dataset via {target} (imported on first use)."

    def _resolve(self) -> Callable[..., Dataset]:
        module, func = self.target.split(":")
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as err:
            if err.name and (module == err.name or module.startswith(err.name + ".")):
                raise DatasetError(f"dataset kind {self.kind!r} is not available: module {module} is missing") from None
            raise DatasetError(f"dataset kind {self.kind!r} needs the Python package {err.name!r}, "
                               "which is not installed") from None
        try:
            return getattr(mod, func)
        except AttributeError:
            raise DatasetError(f"dataset kind {self.kind!r}: {module} has no {func}()") from None

    def __call__(self, path: str, frames: str = "all") -> Dataset:
        return self._resolve()(path, frames)

    def __repr__(self) -> str:
        return f"<dataset loader {self.kind}: {self.target}>"


DATASETS: dict[str, Callable[..., Dataset]] = {
    "7scenes": _LazyLoader("7scenes", "semcond_core.datasets.sevenscenes:load_7scenes"),
    "strecha": _LazyLoader("strecha", "semcond_core.datasets.strecha:load_strecha"),
    "colmap": _LazyLoader("colmap", "semcond_core.datasets.colmap_model:load_colmap"),
    "folder": _LazyLoader("folder", "semcond_core.datasets.folder:load_folder"),
    "synthetic": _LazyLoader("synthetic", "semcond_core.datasets.synthetic:load_synthetic"),
    "bag": _LazyLoader("bag", "semcond_core.datasets.bag:load_bag"),
}


def register_dataset(kind: str, loader: Callable[..., Dataset] | str) -> None:
    """Add a dataset kind: a callable ``loader(path, frames)`` or a lazy ``"module:function"`` string."""
    DATASETS[kind] = _LazyLoader(kind, loader) if isinstance(loader, str) else loader


def _kinds() -> str:
    return ", ".join(f"{k}:PATH" if k != "synthetic" else "synthetic:NAME" for k in DATASETS)


def load_dataset(spec: str, frames: str = "all", poses=None) -> Dataset:
    """Load ``KIND:PATH`` (e.g. ``7scenes:data/7scenes/chess``) with a frame selection applied; ``poses``
    (a :class:`~semcond_core.datasets.bag_poses.BagPoseSource`, ``bag:`` only) reads the poses from a topic."""
    kind, sep, path = str(spec).partition(":")
    kind = kind.strip().lower()
    if not sep or not kind or not path.strip():
        raise DatasetError(f"dataset {spec!r} is not KIND:PATH; valid kinds: {_kinds()}")
    if kind not in DATASETS:
        raise DatasetError(f"unknown dataset kind {kind!r} in {spec!r}; valid kinds: {_kinds()}")
    if poses is not None:
        if kind != "bag":
            raise InputError(f"--pose-topic reads poses from a bag; {spec!r} is a {kind} dataset")
        from .bag import load_bag

        return load_bag(path.strip(), frames, poses)
    return DATASETS[kind](path.strip(), frames)
