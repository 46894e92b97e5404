"""What one query's localization attempts share: the covisible retry reuses the first attempt's work.

A query refused as ``ambiguous`` is localized once more with the retrieved images plus covisible ones
(:func:`semcond_core.retrieval.covisible_expansion`). Everything of the first attempt that depends only on the
query's features and one map image (or one set of them) is the same in the retry, so it is kept here and not
computed again:

* each map image's 2D–3D matches (:meth:`Localizer.image_matches` per image: an image's matches do not depend on
  which other images are matched in the same pass, ``matching.match_one_to_many``);
* each covisibility group's hypothesis PnP, keyed by its images in order and their match objects (the same
  inputs give the same seeded RANSAC result: :meth:`semcond_core.verification.Verifier.prepare`);
* the whole-map scorer (scores kept per pose object) and the map's distinct-points matches of the query.
"""
from __future__ import annotations

from typing import Any, Callable, Sequence

from .verification import ImageMatches

_UNSET = object()


class QueryReuse:
    """One query's shared state across :class:`~semcond_core.localization.Localizer` attempts."""

    def __init__(self) -> None:
        self.matches: dict[int, ImageMatches | None] = {}   # map image → its matches (None: none)
        self.group_solves: dict[tuple, Any] = {}             # group key → Pending PnP (Verifier.prepare)
        self.scorer: Callable | None = None                  # pose → whole-map score (Localizer._guided_scorer)
        self._distinct: Any = _UNSET

    def image_matches(self, match: Callable[[list[int]], list[ImageMatches]],
                      candidates: Sequence[int]) -> list[ImageMatches]:
        """``match(candidates)``'s list (images without matches left out, candidates' order), matching only the
        images not matched before."""
        new = [int(c) for c in candidates if int(c) not in self.matches]
        if new:
            got = {m.image: m for m in match(new)}
            for c in new:
                self.matches[c] = got.get(c)
        return [m for m in (self.matches[int(c)] for c in candidates) if m is not None]

    def distinct(self, compute: Callable[[], ImageMatches | None]) -> ImageMatches | None:
        """The distinct-points matches of the query, computed once."""
        if self._distinct is _UNSET:
            self._distinct = compute()
        return self._distinct
