"""Match a query's retrieved images covisibility group by group, so that group PnPs start during matching.

The verification's group PnPs (:meth:`semcond_core.verification.Verifier.prepare`) need only their own images'
matches, and the groups of retrieved images that show other places run RANSAC to its trial cap — the verify
stage's critical path when they are submitted after *all* images are matched. Matching keeps about one core
busy and leaves the second partly idle, so the localizer matches first the covisibility components of the
retrieved images *other* than the best-retrieved image's (the true place's, whose PnP stops early), submits their
group PnPs at once (:meth:`~semcond_core.verification.Verifier.prepare_group`), and matches the best-retrieved
image's component while they run.

Exact by construction: an image's matches do not depend on which other images are matched in the same call
(:func:`semcond_core.matching.match_one_to_many`), the result lists every candidate in the candidates' order
(``merge_best`` depends on it), and an early job is registered under the key :meth:`Verifier.prepare` uses — its
images in order and their match objects — so ``prepare`` takes exactly the jobs whose inputs are the same and
submits the others (an image without matches can split a component into several groups, each found the same
way). Modes (``VerificationConfig.match_ahead``): ``others`` matches all the other components in one call (one
call more than before), ``groups`` one call per component (earlier starts, more calls), ``off`` one call.
"""
from __future__ import annotations

import contextlib
from typing import Callable, Sequence

from .query_reuse import QueryReuse
from .verification import ImageMatches, group_images

#: ``match(images)`` → their matches (images without matches left out), the localizer's ``image_matches``
Match = Callable[[list[int]], list[ImageMatches]]


def matching_batches(candidates: Sequence[int], shared: Callable[[int], dict[int, int]], min_shared: int,
                     mode: str = "others") -> list[list[int]]:
    """The calls to match ``candidates`` in: the covisibility components (``min_shared`` points) that do not hold
    the best-retrieved image (``candidates[0]``) first — one call each (``groups``) or together (``others``) — then
    the one that does. One call of all when there is one component or ``mode`` is ``off``."""
    cands = [int(c) for c in candidates]
    if mode == "off" or len(cands) < 2:
        return [cands]
    comps = group_images(cands, shared, min_shared)
    if len(comps) < 2:
        return [cands]
    lead = next(c for c in comps if cands[0] in c)
    others = [c for c in comps if c is not lead]
    if mode == "others":
        others = [[i for c in others for i in c]]
    return others + [lead]


def match_ahead(match: Match, candidates: Sequence[int], batches: Sequence[Sequence[int]], reuse: QueryReuse,
                on_batch: Callable[[list[ImageMatches]], object], threads_after: int | None = None) -> list[ImageMatches]:
    """Match ``candidates`` in ``batches`` (:func:`matching_batches`) through ``reuse`` (images matched before are not
    matched again); ``on_batch`` gets each batch's matches but the last's as soon as they are there (the caller
    submits their group PnPs). ``threads_after``: torch intra-op threads for the batches after the first (None: as
    the caller), so that the matcher's parallel GEMMs do not wait for a core the group PnPs hold (the matches are
    the same with any thread count: :mod:`semcond_core.matching`). Returns the matches of all candidates in the
    candidates' order, as one call gives."""
    from .matching import intra_op_threads

    batches = list(batches)
    for k, batch in enumerate(batches[:-1]):
        with intra_op_threads(threads_after) if k and threads_after else contextlib.nullcontext():
            on_batch(reuse.image_matches(match, batch))
    with intra_op_threads(threads_after) if len(batches) > 1 and threads_after else contextlib.nullcontext():
        return reuse.image_matches(match, candidates)
