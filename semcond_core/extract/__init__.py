"""Base extractors behind one interface (:class:`BaseExtractor`); add one with a file + a registry line."""
from __future__ import annotations

from typing import Any

from ..errors import InputError
from .base import BaseExtractor, KeypointSet
from .sift import SiftExtractor
from .xfeat import XFeatExtractor

EXTRACTORS: dict[str, type[BaseExtractor]] = {
    XFeatExtractor.name: XFeatExtractor,
    SiftExtractor.name: SiftExtractor,
}


def build_extractor(name: str, **kwargs: Any) -> BaseExtractor:
    """Instantiate a registered extractor in eval mode on the CPU (move it with ``.to(device)``)."""
    if name not in EXTRACTORS:
        raise InputError(f"unknown extractor {name!r}; choose one of: {', '.join(sorted(EXTRACTORS))}")
    try:
        return EXTRACTORS[name](**kwargs).eval()
    except TypeError as err:
        raise InputError(f"bad options for extractor {name!r}: {err}") from err


__all__ = ["BaseExtractor", "KeypointSet", "EXTRACTORS", "build_extractor", "XFeatExtractor", "SiftExtractor"]
