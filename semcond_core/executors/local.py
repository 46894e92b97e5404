"""The local executor: today's single-process path (the driver's own method, images in dataset order)."""
from __future__ import annotations

from typing import Callable, Iterator, Sequence

from ..types import Features
from .base import ExecutorConfig, ExtractionResult, PairChunk, PairResult, ProgressHook
from .work import VerifyContext, extract_image, match_chunk


class LocalExecutor:
    name = "local"

    def __init__(self, config: ExecutorConfig = ExecutorConfig(), on_progress: ProgressHook | None = None) -> None:
        self.config = config
        self.on_progress = on_progress

    def extract(self, images: Sequence, method, settings) -> Iterator[ExtractionResult]:
        for n, im in enumerate(images, start=1):
            yield extract_image(method, im)
            if self.on_progress:
                self.on_progress("extract", n)

    def match(self, chunks: Sequence[PairChunk], feature_source: Callable[[int], Features], method, settings,
              context: VerifyContext, names: Sequence[str] | None = None) -> Iterator[list[PairResult]]:
        for n, chunk in enumerate(chunks, start=1):
            yield match_chunk(method, chunk, {k: feature_source(k) for k in chunk.images}, context)
            if self.on_progress:
                self.on_progress("match", n)

    def close(self) -> None:
        pass
