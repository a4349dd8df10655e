"""The project's own exception types.

* :class:`FormatError` (a ``ValueError``): a file that cannot be read back as what it claims
  to be -- empty, truncated, corrupted, not an npz archive, a missing or malformed header, a
  wrong format version, the wrong kind of file, a missing array member, a pickled payload.
  The message names the file and the problem; the low-level cause (``BadZipFile``,
  ``zlib.error``, ``JSONDecodeError`` ...) is kept as ``__cause__`` but never escapes.
* :class:`MissingFileError`: no file at the path. It is both a :class:`FormatError` (so one
  ``except ValueError`` covers every bad input) and a ``FileNotFoundError`` (so code that
  already handles missing files keeps working).
"""

from __future__ import annotations

__all__ = ["FormatError", "MissingFileError"]


class FormatError(ValueError):
    """A file is not a valid file of the expected kind; the message names the file."""


class MissingFileError(FormatError, FileNotFoundError):
    """There is no file at the given path (also a ``FileNotFoundError``)."""

    def __init__(self, message: str, path=None):
        super().__init__(message)
        self.filename = None if path is None else str(path)

    def __str__(self) -> str:  # the message (OSError's "[Errno None] None: 'path'" would hide it)
        return str(self.args[0]) if self.args else ""
