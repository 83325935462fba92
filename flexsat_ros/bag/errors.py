"""The errors of the bag package."""


class BagError(Exception):
    """A bag cannot be written or read (I/O error, missing or corrupt files)."""


class BagExistsError(BagError, FileExistsError):
    """The bag directory to be written already exists."""
