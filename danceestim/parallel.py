"""The device layer: where a batch runs, in one place.

The algorithms (:mod:`danceestim.hmm`, the Calculator's kernels) are pure functions of arrays:
one program each, no choice of device, the same under a caller's ``jit`` or ``vmap``. This
module runs such a function host-level over a list of devices (the host's cores under
``--xla_force_host_platform_device_count``, as the CLI configures them; a GPU), one program
(``shard_map``) for all of them, compiled once:

* :func:`map_chunks`: ``fn(chunk, *replicated)`` over the leading axis of a pytree batch in
  equal chunks of at most :data:`FIT_CHUNK` entries, dealt evenly over the devices
  (``baum_welch(devices=...)``: the models of a fit);
* :func:`map_slices`: ``fn(replicated, batch)`` with one ``axis`` of the batch cut into one
  equal slice per device, from :data:`SCORE_SPLIT` entries on
  (:func:`danceestim.calculator.tails_for_windows`: the windows of a scoring pass);
* :func:`local_devices`, :func:`distinct`, :func:`mesh`: the device-list argument and the
  one-axis mesh over it;
* :data:`LOCAL_BATCH`: worlds vmapped at a time inside a device by the simulator
  (:mod:`sim.parallel`);
* :func:`cpu_compiler_options`: XLA:CPU options a program is compiled with whatever the
  process's ``XLA_FLAGS`` say (the simulator's rollouts, the NN baseline's training), those
  this XLA knows.

How the constants are chosen. The chunks of :func:`map_chunks` depend on the batch size only,
never on the number of devices: a batch of ``B`` entries runs as ``max(ceil(B / FIT_CHUNK),
2 if B >= FIT_SPLIT else 1)`` equal chunks (the last padded with copies), so every machine runs
the same chunks and gets the same numbers; the devices only decide which chunks run at the same
time (:data:`ROUND_CHUNKS` a device per call of the program). The slices of :func:`map_slices`
do depend on the device count (one slice a device), which is exact because the sliced axis is
the minor axis of every op of the Calculator's program. Each constant's docstring holds the
measurement behind it.

Imports: JAX, NumPy and the standard library only (never :mod:`danceestim.hmm`: the engine
does not know where it runs).
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.sharding import Mesh, NamedSharding, PartitionSpec

__all__ = ["FIT_CHUNK", "FIT_SPLIT", "ROUND_CHUNKS", "SCORE_SPLIT", "LOCAL_BATCH", "local_devices", "distinct", "mesh",
           "map_chunks", "map_slices", "cpu_compiler_options"]

FIT_CHUNK = 48
"""Models per EM chunk: a larger batch is split into equal chunks of at most this many models
(the last padded with copies), spread over the devices by one program for all of them
(:func:`map_chunks`).
Measured on 2 cores, one device, per 12 models: 34, 25, 23, 21, 23, 22 ms at 12, 24, 48, 96,
192, 384 models, so from ~24 models on the cost is the models', and 48 keeps 2-8 devices busy
from 8-32 subjects up. The chunks depend on the batch size only, never on the number of
devices: every machine runs the same chunks and gets the same numbers."""

FIT_SPLIT = 12
"""A batch of at least this many models (one subject's 12 transition models) runs as at least
two chunks, so a 2-device host fits even one subject on both cores. Measured at the paper's
scale (12 models, N = 10, M = 3, 20 iterations, the cores shared with other work): one
12-model program 66-73 ms, two 6-model programs on one device 72-78 ms, on two devices
37-38 ms."""

ROUND_CHUNKS = 2
"""Chunks a device per call of :func:`map_chunks`' program: a batch of more runs as several
calls of the same program. Two, not one: with a buffer of one chunk XLA folds the loop's
indexing away and fuses, hence rounds, differently (measured), so a chunk's numbers would
depend on how many devices share the batch."""

SCORE_SPLIT = 1024
"""Entries of the sliced axis from which :func:`map_slices` splits a batch over the devices
(the Calculator: padded windows a subject). The windows are the minor axis of every op, so
each device scores a slice with the same arithmetic. Measured on 2 cores: 10,000 windows x 12
models 0.074 s on one device; below ~1,000 windows one program's few milliseconds are not
worth a second dispatch."""

LOCAL_BATCH = 256
"""Worlds per vmapped group inside a device (``lax.map``) of the simulator's batch runners
(:func:`sim.parallel.shard_worlds`): measured at 1,024 worlds on 2 host devices, 256 and 512
ran ~10 % faster than 128 and 64 (the per-op cost is shared by more worlds)."""


def local_devices(devices: Sequence[jax.Device] | str | None) -> list[jax.Device]:
    """``devices`` as a list: ``None`` or ``"local"`` is every local device
    (``jax.local_devices()``); otherwise a non-empty sequence of ``jax.Device`` (a clear
    ``TypeError`` for anything else)."""
    if devices is None or (isinstance(devices, str) and devices == "local"):
        return jax.local_devices()
    what = f"devices must be a non-empty sequence of jax.Device or 'local', got {devices!r}"
    if isinstance(devices, str):
        raise TypeError(what)
    try:
        devices = list(devices)
    except TypeError:
        raise TypeError(what) from None
    if not devices or not all(isinstance(d, jax.Device) for d in devices):
        raise TypeError(what)
    return devices


def distinct(devices: Sequence[jax.Device]) -> list[jax.Device]:
    """``devices`` without repeats, in order: a device named twice is one device of a mesh."""
    return list(dict.fromkeys(devices))


@functools.cache
def mesh(devices: tuple[jax.Device, ...], axis: str = "d") -> Mesh:
    """A one-axis mesh (axis ``axis``) over ``devices`` (distinct). One ``shard_map`` program
    runs on all of them at once and compiles once; one program a device compiles once a device
    (XLA:CPU keys a compiled program by its device, and so does JAX's persistent cache)."""
    return Mesh(np.array(devices, dtype=object), (axis,))


def _leading(batch) -> int:
    return int(jax.tree.leaves(batch)[0].shape[0])


def map_chunks(fn: Callable, batch, *replicated, devices: Sequence[jax.Device] | str | None,
               chunk: int | None = None, split: int | None = None):
    """``fn(batch, *replicated)`` computed in chunks over the leading axis of ``batch``.

    ``fn(chunk_batch, *replicated)`` is a pure function of a chunk of the batch (every leaf's
    leading axis) and the replicated arguments, returning a pytree whose leaves keep that
    leading axis; it is a static argument of the compiled program (pass the same object,
    e.g. a module-level function or a cached factory's, to reuse the program). The batch is
    cut into ``n = max(ceil(B / chunk), 2 if B >= split else 1)`` equal chunks (the last padded
    with copies of the last entry, whose results are dropped): :data:`FIT_CHUNK` and
    :data:`FIT_SPLIT` unless given. One chunk runs on the first device; more run on every
    device of ``devices`` (:func:`local_devices`; a device named twice counts once), as one
    program over them (``shard_map``) that each device runs on its share of the chunks one
    after another, the devices at the same time, in rounds of :data:`ROUND_CHUNKS` chunks a
    device. The results are gathered in order on the first device; the same numbers bit for
    bit on any devices of one platform (each chunk runs the same loop body on any number of
    devices). An empty batch gives empty results on the first device.
    """
    chunk = FIT_CHUNK if chunk is None else int(chunk)
    split = FIT_SPLIT if split is None else int(split)
    devices = local_devices(devices)
    flat = _leading(batch)
    if flat == 0:  # an empty batch: empty results (no chunk to run)
        shapes = jax.eval_shape(fn, batch, *replicated)
        return jax.device_put(jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes), devices[0])
    n = max(-(-flat // chunk), 2 if flat >= split else 1)
    size = -(-flat // n)
    # One chunk: the first device. More: every device (one with no chunk in a round gets a
    # count of 0), so the program depends on the chunk size and the devices, not the chunk count.
    use = tuple(distinct(devices)[: 1 if n == 1 else None])
    nd = len(use)
    on = mesh(use)
    spread, rep = NamedSharding(on, PartitionSpec("d")), NamedSharding(on, PartitionSpec())
    replicated = jax.device_put(replicated, rep)
    # Rounds of up to ROUND_CHUNKS chunks a device, dealt evenly: chunk j of a round to device
    # j mod nd, slot j // nd of its buffer. Every round is sent before any chunk is queued.
    width = nd * ROUND_CHUNKS * size  # entries a round's program takes
    rounds, back = [], []
    # The batch copied to every device of the mesh (no program), and each round's entries taken
    # from it on the devices: one gather program a round, its result already spread.
    on_mesh = jax.device_put(batch, rep)
    for first in range(0, n, nd * ROUND_CHUNKS):
        j = np.arange(min(nd * ROUND_CHUNKS, n - first))
        home = (j % nd) * ROUND_CHUNKS + j // nd  # the chunk's slot in the round's buffer
        entries = np.full((nd * ROUND_CHUNKS, size), flat - 1)  # free slots: copies, never run
        entries[home] = np.minimum((first + j)[:, None] * size + np.arange(size), flat - 1)
        back.append(len(rounds) * width + home[:, None] * size + np.arange(size))
        counts = np.bincount(j % nd, minlength=nd).astype(np.int32)
        rounds.append((_taker(spread)(on_mesh, entries.reshape(-1)), jax.device_put(counts, spread)))
    outs = [_chunks_on_mesh(part, counts, *replicated, fn=fn, mesh=on, size=size) for part, counts in rounds]
    return _join([jax.device_put(x, devices[0]) for x in outs], np.concatenate(back).reshape(-1)[:flat])


@partial(jax.jit, static_argnames=("fn", "mesh", "size"))
def _chunks_on_mesh(batch, count, *replicated, fn, mesh, size: int):
    """``fn`` on chunks of ``size`` entries of ``batch`` (split evenly over ``mesh``: a buffer
    of :data:`ROUND_CHUNKS` chunks a device), one program compiled once for all the devices
    (one program a device compiled once a device: a default sweep's fits on 2 devices were 6
    programs, 46 s of compiling).

    Each device loops over the first ``count`` (``[devices]``, one each) chunks of its buffer.
    ``count`` is data, so XLA keeps the loop and every chunk runs the same loop body on any
    number of devices: the same numbers bit for bit on 1, 2 or 3 devices (tested). An SPMD
    program does not always round like the same arithmetic compiled as a plain program (XLA
    fuses it a little differently), so every call of :func:`map_chunks` runs this program,
    even a single chunk on one device."""

    def local(batch, count, *replicated):
        chunks = jax.tree.map(lambda x: x.reshape((-1, size) + x.shape[1:]), batch)
        k = _leading(chunks)
        step = _jitted(fn)
        shapes = jax.eval_shape(step, jax.tree.map(lambda x: x[0], chunks), *replicated)
        out = jax.tree.map(lambda s: jnp.zeros((k,) + s.shape, s.dtype), shapes)

        def run(i, out):
            part = jax.tree.map(lambda x: lax.dynamic_index_in_dim(x, i, keepdims=False), chunks)
            res = step(part, *replicated)
            return jax.tree.map(lambda buf, x: lax.dynamic_update_index_in_dim(buf, x, i, 0), out, res)

        out = lax.fori_loop(0, count[0], run, out)
        return jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), out)

    spec, rep = PartitionSpec("d"), PartitionSpec()
    return jax.shard_map(local, mesh=mesh, in_specs=(spec, spec) + (rep,) * len(replicated), out_specs=spec,
                         check_vma=False)(batch, count, *replicated)


@functools.cache
def _taker(sharding: NamedSharding) -> Callable:
    """``(batch, index) -> the entries index of the batch`` (every leaf's first axis) as one
    program whose result lands on ``sharding``. The batch on its one device put straight onto
    several would be cut by one small program a leaf."""
    return jax.jit(_take, out_shardings=sharding)


def _take(batch, index):
    return jax.tree.map(lambda x: x[index], batch)


@functools.cache
def _jitted(fn: Callable) -> Callable:
    """``fn`` under ``jax.jit``: traced once for its output shapes and once more in the chunk
    loop, the second trace is JAX's cache hit, not a second trace of the whole algorithm."""
    return jax.jit(fn)


@jax.jit
def _join(outs, index):
    """The rounds' results, concatenated, at ``index``: the batch in order."""
    return jax.tree.map(lambda *xs: jnp.concatenate(xs)[index], *outs)


def map_slices(fn: Callable, replicated, batch, *, axis: int, devices: Sequence[jax.Device] | str | None,
               split: int | None = None, out_axis: int = -1):
    """``fn(replicated, batch)`` with ``batch``'s axis ``axis`` cut into one equal slice per device.

    ``fn`` is a pure function (a static argument of the compiled program) whose output keeps
    the sliced axis, at ``out_axis`` of every output leaf, and in which that axis is a pure
    batch axis (no op combines its entries), so each slice has the same arithmetic as the whole.
    From ``split`` (:data:`SCORE_SPLIT` unless given) entries on, the axis is cut into one slice
    per device of ``devices`` (:func:`local_devices`; a device named twice counts once), the
    last padded with copies of the last entry; below it one device. One program over the devices
    (``shard_map``), gathered on the first device with the padding dropped: the same numbers bit
    for bit on any devices of one platform. ``batch`` (one array) may be a NumPy array: it is
    padded on the host and sent once.
    """
    split = SCORE_SPLIT if split is None else int(split)
    devices = local_devices(devices)
    width = batch.shape[axis]
    use = distinct(devices)[: 1 if width < split else None]
    n = len(use)
    size = -(-width // n)
    if n * size > width:
        xp = np if isinstance(batch, np.ndarray) else jnp
        last = lax.slice_in_dim(batch, width - 1, width, axis=axis) if xp is jnp else np.take(batch, [-1], axis=axis)
        batch = xp.concatenate([batch, xp.repeat(last, n * size - width, axis=axis)], axis=axis)
    on = mesh(tuple(use))
    replicated = jax.device_put(replicated, NamedSharding(on, PartitionSpec()))
    axis = axis % batch.ndim
    batch = jax.device_put(batch, NamedSharding(on, PartitionSpec(*([None] * axis), "d")))
    out = _slices_on_mesh(replicated, batch, fn=fn, mesh=on, axis=axis, out_axis=out_axis)
    return _first(jax.device_put(out, devices[0]), width, out_axis)


@partial(jax.jit, static_argnames=("fn", "mesh", "axis", "out_axis"))
def _slices_on_mesh(replicated, batch, *, fn, mesh, axis: int, out_axis: int):
    """``fn`` on a slice of ``batch`` (axis ``axis``) a device, one program compiled once for
    all the devices. Every call of :func:`map_slices` runs this program, one device or
    several: the sliced axis is a pure batch axis of ``fn``, so each slice has the same
    arithmetic and the numbers are the same bit for bit on any number of devices (tested); an
    SPMD program does not always round like the same arithmetic compiled as a plain program."""
    shapes = jax.eval_shape(fn, replicated, batch)
    out = jax.tree.map(lambda s: PartitionSpec(*([None] * (out_axis % len(s.shape))), "d"), shapes)
    return jax.shard_map(fn, mesh=mesh, in_specs=(PartitionSpec(), PartitionSpec(*([None] * axis), "d")),
                         out_specs=out, check_vma=False)(replicated, batch)


@partial(jax.jit, static_argnames=("width", "axis"))
def _first(tree, width: int, axis: int):
    """The first ``width`` entries of axis ``axis`` of every leaf (the padding dropped)."""
    return jax.tree.map(lambda x: lax.slice_in_dim(x, 0, width, axis=axis % x.ndim), tree)


@functools.cache
def _known_cpu_option(name: str, value) -> bool:
    try:
        jax.jit(lambda x: x + 1, compiler_options={name: value}).lower(jnp.zeros(1)).compile()
    except Exception:  # noqa: BLE001 -- an XLA without the option: its default
        return False
    return True


def cpu_compiler_options(options: dict) -> dict:
    """Those of ``options`` (XLA:CPU compile options, e.g. ``{"xla_cpu_use_fusion_emitters":
    True}``) that this XLA knows, where the default backend is the CPU (``{}`` elsewhere): for
    ``jax.jit(..., compiler_options=...)``, which applies them to that program only, over the
    process's ``XLA_FLAGS``. Each option is tried once per process on a one-op program."""
    if jax.default_backend() != "cpu":
        return {}
    return {name: value for name, value in options.items() if _known_cpu_option(name, value)}

