"""How a batch of worlds is compiled and spread over devices and processes.

The batch runners (:func:`sim.physics.run_worlds`, :func:`sim.closed_loop.run_closed_worlds`)
take from here:

* :data:`XLA_CPU_OPTIONS` (:func:`compiler_options`): the XLA:CPU options every rollout
  program is compiled with;
* :func:`splits` and :func:`shard_worlds`: whether a batch is split over every device
  (``jax.devices()``: the host's, ``--xla_force_host_platform_device_count``, and after
  ``jax.distributed.initialize`` every process's, :mod:`sim.distributed`) and the
  ``shard_map`` that does it (over :func:`danceestim.parallel.mesh`), :data:`LOCAL_BATCH`
  worlds vmapped at a time inside a device (the constant lives in :mod:`danceestim.parallel`
  with its measurement; re-exported here);
* :func:`device_model`: the MJX model on a device this process can read.

Imports: JAX, NumPy, :mod:`danceestim.parallel` and :mod:`sim.model`; nothing about the dances.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.experimental import multihost_utils
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from danceestim.parallel import LOCAL_BATCH, cpu_compiler_options, mesh
from danceestim.sim.model import for_mjx, mj_model, mjx_model
from danceestim.sim.model import mjx as load_mjx

__all__ = ["LOCAL_BATCH", "XLA_CPU_OPTIONS", "compiler_options", "device_model", "shard_worlds", "splits"]

# XLA:CPU compile options for the rollout, measured on this model (jax.profiler, 2-core host):
# * YNNPACK fusions off: on by default in this jaxlib, they ran the step's tiny per-world
#   reductions (e.g. ``[W, 3, 6] -> [W, 6]``) at ~0.3 ms a call, a third of the whole step;
# * the legacy elemental emitters instead of the fusion emitters: 20-30 % faster on the
#   hundreds of small fusions of a step (float32 round-off differs, ~1e-5 N on the F/T).
XLA_CPU_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": "", "xla_cpu_use_fusion_emitters": False}

@functools.cache
def compiler_options() -> dict:
    """Those of :data:`XLA_CPU_OPTIONS` that this XLA knows, where the backend is the CPU
    (:func:`danceestim.parallel.cpu_compiler_options`)."""
    return cpu_compiler_options(XLA_CPU_OPTIONS)


def splits(n_worlds: int) -> bool:
    """Whether a batch of ``n_worlds`` is split over every device with :func:`shard_worlds`
    (several devices, every one the same share); otherwise it runs as one ``jit(vmap)``."""
    n_dev = jax.device_count()  # every process's (jax.distributed); the host's otherwise
    return n_dev > 1 and n_worlds % n_dev == 0


def shard_worlds(one, local_batch: int):
    """``run(rep, world)``: ``one(rep, world_i)`` for every world, ``shard_map`` over every
    device, ``local_batch`` (:data:`LOCAL_BATCH`) worlds vmapped at a time inside each
    (``lax.map``); ``rep`` is replicated (the model, an estimator), ``world`` a pytree with ``W``
    leading. Under ``jax.distributed`` every process passes all worlds, simulates its own
    devices' share and gets all of them back (an all-gather)."""
    on = mesh(tuple(jax.devices()), "w")

    def local(rep, world):
        return lax.map(lambda a: one(rep, a), world, batch_size=local_batch)

    fn = jax.jit(jax.shard_map(local, mesh=on, in_specs=(P(), P("w")), out_specs=P("w"), check_vma=False),
                 compiler_options=compiler_options())
    rep_s, part = NamedSharding(on, P()), NamedSharding(on, P("w"))
    if jax.process_count() == 1:
        return lambda rep, world: fn(jax.device_put(rep, rep_s), jax.device_put(world, part))

    def run(rep, world):  # every process holds all inputs: each puts its own devices' slices, then all gather
        out = fn(_global(rep, rep_s), _global(world, part))
        return multihost_utils.process_allgather(out, tiled=True)

    return run


def _global(tree, sharding):
    """A global array of every leaf (the same value in every process; each process places only
    its own devices' slices: no cross-process check or transfer, unlike ``device_put``)."""

    def put(x):
        if jnp.issubdtype(x.dtype, jax.dtypes.prng_key):  # typed keys: place the raw words, wrap them back
            return jax.random.wrap_key_data(put(jax.random.key_data(x)), impl=jax.random.key_impl(x))
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])

    return jax.tree.map(put, tree)


def device_model():
    """The MJX model the batch runners pass as data: :func:`sim.model.mjx_model`, or under
    ``jax.distributed`` with several processes the same model on this process's first device."""
    return mjx_model() if jax.process_count() == 1 else _process_mjx_model()


@functools.cache
def _process_mjx_model():
    """:func:`sim.model.mjx_model` on this process's first device (``mjx.put_model`` puts it on
    ``jax.devices()[0]``: under ``jax.distributed``, process 0's device, which the others cannot
    read)."""
    mjx = load_mjx()

    return mjx.put_model(for_mjx(mj_model()), device=jax.local_devices()[0])
