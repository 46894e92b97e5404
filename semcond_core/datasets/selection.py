"""Frame selections: ``all | even | odd | every=K | train | test``.

``even``/``odd``/``every=K`` index the frames in the dataset's sorted (natural name) order, so the result
does not depend on the order in which a loader happened to list files. ``train``/``test`` keep the frames
whose sequence (first path component of the name, e.g. ``seq-01``) is in the dataset's split.
"""
from __future__ import annotations

import re
from pathlib import Path
from typing import Mapping, Sequence, TypeVar

from ..errors import DatasetError
from .base import PosedImage, data_lines, natural_key

SELECTIONS = ("all", "even", "odd", "every=K", "train", "test")
_EVERY_RE = re.compile(r"^every=(\d+)$")
_SEQ_RE = re.compile(r"^sequence(\d+)$", re.IGNORECASE)

T = TypeVar("T", bound=PosedImage)


def _invalid(selection: str, why: str = "") -> DatasetError:
    extra = f" ({why})" if why else ""
    return DatasetError(f"invalid frame selection {selection!r}{extra}; valid: {' | '.join(SELECTIONS)}")


def sequence_of(name: str) -> str:
    """Sequence of a frame name: its first path component (``seq-01/frame-000000.color.png`` → ``seq-01``)."""
    n = name.replace("\\", "/")
    return n.split("/", 1)[0] if "/" in n else ""


def select_frames(images: Sequence[T], selection: str,
                  splits: Mapping[str, set[str] | frozenset[str]] | None = None) -> tuple[T, ...]:
    """Frames chosen by ``selection``, in sorted name order. Raises :class:`DatasetError` on a bad string."""
    sel = str(selection).strip().lower()
    ordered = sorted(images, key=lambda im: natural_key(im.name))
    if sel == "all":
        return tuple(ordered)
    if sel == "even":
        return tuple(ordered[0::2])
    if sel == "odd":
        return tuple(ordered[1::2])
    m = _EVERY_RE.match(sel)
    if m:
        k = int(m.group(1))
        if k < 1:
            raise _invalid(selection, "K must be a positive integer")
        return tuple(ordered[0::k])
    if sel.startswith("every"):
        raise _invalid(selection, "K must be a positive integer, e.g. every=5")
    if sel in ("train", "test"):
        if not splits or sel not in splits:
            raise DatasetError(f"frame selection {sel!r} needs a dataset with train/test splits "
                               "(7-Scenes TrainSplit.txt / TestSplit.txt); this one has none — "
                               "use all | even | odd | every=K")
        seqs = set(splits[sel])
        return tuple(im for im in ordered if sequence_of(im.name) in seqs)
    raise _invalid(selection)


def read_split_file(path: Path) -> frozenset[str]:
    """7-Scenes split file: one ``sequenceN`` per line → ``{"seq-0N", ...}``."""
    out = set()
    for line_no, line in data_lines(path):
        m = _SEQ_RE.match(line.strip())
        if not m:
            raise DatasetError(f"{path}, line {line_no}: expected 'sequenceN', got {line.strip()!r}")
        out.add(f"seq-{int(m.group(1)):02d}")
    return frozenset(out)
