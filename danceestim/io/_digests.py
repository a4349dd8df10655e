"""The SHA-256 digests that make written files verifiable (package-private).

A written bag and a written Parquet file carry a digest of their content under
:data:`DIGEST_KEY`; on read the content is hashed again and compared (:func:`check_digest`).
:func:`digest_parts` hashes a list of named parts; which parts a format's digest covers is
that format's module's business (``rosbag._bag_parts``, ``tables._table_parts``).

Imports: numpy, the standard library, ``danceestim.errors`` and ``danceestim.files``.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence

import numpy as np

from danceestim.errors import FormatError
from danceestim.files import canonical_json

__all__ = ["DIGEST_KEY", "check_digest", "digest_parts", "stored_digest", "without_digest"]

DIGEST_KEY = "sha256"  # the digest's key in a bag's /dance/info and in a Parquet file's danceestim metadata


def digest_parts(parts: Sequence[tuple[str, object]]) -> str:
    """The SHA-256 (hex) of named parts, in order: a numpy array by its dtype, shape and
    little-endian bytes, anything else by its canonical JSON (sorted keys, no spaces; ``repr``
    of what JSON has no form for). Every name and body is length-prefixed, so two different
    lists of parts never hash alike."""
    h = hashlib.sha256()
    for name, value in parts:
        if isinstance(value, np.ndarray):
            a = np.ascontiguousarray(value)
            if a.dtype.byteorder == ">":
                a = a.astype(a.dtype.newbyteorder("<"))
            head, body = f"{name}|{a.dtype.str}|{a.shape}", a.tobytes()
        else:
            head, body = f"{name}|json", canonical_json(value, default=repr)
        for b in (head.encode(), body):
            h.update(len(b).to_bytes(8, "little"))
            h.update(b)
    return h.hexdigest()


def stored_digest(container: dict, where: str) -> str | None:
    """The digest a file carries (``None``: it has none), checked for form."""
    if DIGEST_KEY not in container:
        return None
    v = container[DIGEST_KEY]
    if not (isinstance(v, str) and len(v) == 64 and all(c in "0123456789abcdef" for c in v)):
        raise FormatError(f"{where}: bad {DIGEST_KEY!r}: {v!r:.80} (a SHA-256 digest is 64 lowercase hex digits)")
    return v


def check_digest(stored: str, parts: Sequence[tuple[str, object]], path, what: str) -> None:
    if digest_parts(parts) != stored:
        raise FormatError(
            f"{path}: its content does not match the SHA-256 digest written with it ({what}): it was changed or "
            "corrupted after it was written"
        )


def without_digest(info: dict) -> dict:
    return {k: v for k, v in info.items() if k != DIGEST_KEY}
