"""Annotation aliases shared by ``sim``'s modules (axis names as in :mod:`danceestim.shapes`)."""

from __future__ import annotations

from jaxtyping import Array, Float, Key, UInt32

from danceestim.shapes import ArrayLike

__all__ = ["Scalar", "WorldKeys"]

Scalar = Float[ArrayLike, ""] | float
"""A real scalar: a Python float (the native loop, host code) or a 0-d array (traced in MJX)."""

WorldKeys = Key[Array, " W"] | UInt32[Array, "W 2"]
"""One PRNG key per world: typed keys (``jax.random.key``) or raw ``uint32`` pairs."""
