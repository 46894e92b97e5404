"""Exceptions with messages meant for users: the CLI prints ``str(err)`` as one line and exits 2."""


class SemcondError(Exception):
    """Base class for every error the CLI reports as a single line."""


class DatasetError(SemcondError):
    """A dataset path, file or selection is missing or malformed (message names the file/line)."""


class MapError(SemcondError):
    """A map bundle is missing, truncated, of another format version or built with other features."""


class CheckpointError(SemcondError):
    """A checkpoint is missing, not ours, or for another extractor/backbone."""


class InputError(SemcondError):
    """An image or argument has the wrong shape, dtype or value."""
