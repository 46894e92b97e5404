"""Output paths of the ``semcond`` commands, checked before any work starts.

A results file, JSON, plot or output directory that cannot be written was found only at the very end
(after localizing every frame or replaying the whole bag), as an ``unexpected IsADirectoryError`` /
``FileExistsError``: the work was lost and the line did not say which flag was wrong. The CLI checks every
output a subcommand declares (``set_defaults(outputs=...)``) first and refuses a bad one with one line.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable

from .errors import InputError

FILE = "file"
DIRECTORY = "directory"
BAG = "bag"   # a directory named as ``bag write --out`` takes it: ``NAME.mcap`` / ``NAME.db3`` is the directory NAME
RESULTS = "results"   # ``localize --results FILE``: a FILE, and the FILE.cov and FILE.failures written next to it
REPLACED = "replaced"  # a FILE written elsewhere and renamed over the name (``export``): a read-only one is no obstacle


def check_output(path: str | os.PathLike, flag: str, kind: str) -> None:
    """Raise :class:`InputError` naming ``flag`` when ``path`` cannot be created as a ``kind`` (``FILE``,
    ``DIRECTORY``, ``BAG``, ``RESULTS``: the file and its companions, or ``REPLACED``): it exists as the other
    kind, an existing file is read-only (not for ``REPLACED``: renamed over, not written), a parent is a file, or
    the nearest existing folder is not writable. Missing parent folders are fine (the commands create them)."""
    p = Path(path).expanduser()
    if kind == BAG:   # the directory the bag is written to, not the name given (a file NAME.mcap is no obstacle)
        from .datasets.bag import bag_dir_and_storage

        p, kind = bag_dir_and_storage(p)[0], DIRECTORY
        if p.exists() and not p.is_dir():
            raise InputError(f"{flag} {path}: {p}, the bag's directory, is a file, not a directory; choose "
                             "another path or remove the file")
    if kind == RESULTS:   # the companions are written after every frame too: a bad one lost all of that work
        from .results_io import covariance_path, failures_path

        check_output(path, flag, FILE)
        for companion in (covariance_path(p), failures_path(p)):
            check_output(companion, f"{flag} {path}: its companion", FILE)
        return
    replaced = kind == REPLACED
    kind = FILE if replaced else kind
    if kind == FILE and p.is_dir():
        raise InputError(f"{flag} {path} is a directory, not a file; give a file path (inside it, or elsewhere)")
    if kind == FILE and not replaced and p.is_file() and not os.access(p, os.W_OK):
        raise InputError(f"{flag} {path} exists and is read-only (permission denied); choose another path or make "
                         "it writable")
    if kind == DIRECTORY and p.exists() and not p.is_dir():
        raise InputError(f"{flag} {path} is a file, not a directory; give a directory (it is created) or remove "
                         "the file")
    existing = p if kind == DIRECTORY and p.is_dir() else next((q for q in p.parents if q.exists()), None)
    if existing is None:
        return
    if not existing.is_dir():
        raise InputError(f"{flag} {path}: {existing} is a file, not a directory; choose another path")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise InputError(f"{flag} {path}: cannot write in {existing} (permission denied); choose another path")


def check_outputs(args, outputs: Iterable[tuple[str, str, str]]) -> None:
    """:func:`check_output` for each ``(attribute, flag, kind)`` whose value in ``args`` is set."""
    for attr, flag, kind in outputs:
        value = getattr(args, attr, None)
        if value:
            check_output(value, flag, kind)
