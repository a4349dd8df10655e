"""Host-level placement over the local devices, shared by the fit's chunks
(:func:`danceestim.hmm.learning.baum_welch`) and the Calculator's window slices
(:func:`danceestim.calculator.tails_for_windows`): the device list argument, and the mesh
over which one program (``shard_map``) runs on all of them, compiled once."""

from __future__ import annotations

import functools
from collections.abc import Sequence

import jax
import numpy as np
from jax.sharding import Mesh


def local(devices: Sequence[jax.Device] | None) -> list[jax.Device]:
    """``devices`` as a list (default: every local device); a clear error for anything else."""
    devices = jax.local_devices() if devices is None else list(devices)
    if not devices or not all(isinstance(d, jax.Device) for d in devices):
        raise TypeError(f"devices must be a non-empty sequence of jax.Device, got {devices!r}")
    return devices


def distinct(devices: Sequence[jax.Device]) -> list[jax.Device]:
    """``devices`` without repeats, in order: a device named twice is one device of a mesh."""
    return list(dict.fromkeys(devices))


@functools.cache
def mesh(devices: tuple[jax.Device, ...]) -> Mesh:
    """A one-axis mesh (axis ``"d"``) over ``devices`` (distinct). One ``shard_map`` program
    runs on all of them at once and compiles once; one program a device compiles once a device
    (XLA:CPU keys a compiled program by its device, and so does JAX's persistent cache)."""
    return Mesh(np.array(devices, dtype=object), ("d",))
