"""One population simulation over several processes, with ``jax.distributed``.

Every process runs the same program: it calls :func:`initialize` first (before JAX computes
anything), then the same :func:`sim.simulate` call. The worlds are split over the *global*
device mesh (``jax.devices()``, every process's devices): each process simulates the worlds of
its own devices, the results are all-gathered, and every process returns the same complete
:class:`danceestim.data.Dataset`. Every world draws from its own key (:func:`sim.plan_worlds`),
so the dances do not depend on how many processes or devices share the work: bit for bit the
same as one process with as many devices (the same per-device program), and within float32
round-off (~1e-5 N) of one process on one device (a different compiled program).

On CPU the processes' collectives go over TCP with gloo (``jax_cpu_collectives_implementation``,
set here). Run it as (one line per process; here 2 processes on one machine)::

    python -m danceestim.sim.distributed --coordinator localhost:12345 --num-processes 2 --process-id 0 --out d.npz &
    python -m danceestim.sim.distributed --coordinator localhost:12345 --num-processes 2 --process-id 1

or, in a script of your own::

    from danceestim import sim
    sim.distributed.initialize("host0:12345", num_processes=2, process_id=i)
    ds = sim.simulate(["A", "C"], PAPER_SEQUENCES, 15, key=jax.random.key(0))  # every process: all worlds

``coordinator_address`` may also come from ``JAX_COORDINATOR_ADDRESS``, and on a cluster JAX
detects all three arguments itself (SLURM, Open MPI, ...: ``jax.distributed.initialize``).
"""

from __future__ import annotations

import argparse
import pathlib
from collections.abc import Sequence

import jax

from danceestim import PAPER_SEQUENCES, sim
from danceestim.runtime import backends_started

__all__ = ["initialize", "main", "shutdown"]


def initialize(coordinator_address: str | None = None, num_processes: int | None = None,
               process_id: int | None = None, *, local_devices: int | None = None,
               cpu_collectives: str = "gloo", **kwargs) -> None:
    """Join this process to a group of ``num_processes`` that simulate one population together.

    Call it before JAX runs its first computation (JAX's backends start then).

    Args:
        coordinator_address: ``host:port`` of process 0's coordinator service (every process
            passes the same one); ``None``: ``JAX_COORDINATOR_ADDRESS`` or a cluster's own.
        num_processes, process_id: the group's size and this process's index (``0`` runs the
            coordinator); ``None``: detected on a supported cluster.
        local_devices: CPU devices of this process (``jax_num_cpu_devices``); ``None``: JAX's
            default, one, or ``--xla_force_host_platform_device_count`` from ``XLA_FLAGS``.
        cpu_collectives: cross-process collectives on CPU ("gloo", over TCP, or "mpi").
        **kwargs: passed to ``jax.distributed.initialize`` (e.g. ``initialization_timeout``).
    """
    # None (this JAX cannot tell): jax.distributed.initialize still refuses a started backend, with its own RuntimeError
    if backends_started():
        raise RuntimeError("sim.distributed.initialize must run before JAX's first computation")
    jax.config.update("jax_cpu_collectives_implementation", cpu_collectives)
    if local_devices is not None:
        jax.config.update("jax_num_cpu_devices", int(local_devices))
    jax.distributed.initialize(coordinator_address, num_processes, process_id, **kwargs)


def shutdown() -> None:
    """Leave the group (``jax.distributed.shutdown``; also done at exit)."""
    jax.distributed.shutdown()


def main(argv: Sequence[str] | None = None) -> None:
    """``python -m danceestim.sim.distributed``: one process of a distributed simulation (without
    ``--coordinator``, ``--num-processes`` and ``--process-id``: a plain single process); process
    0 (``--all-write``: every process, its index before the suffix) saves the Dataset."""
    p = argparse.ArgumentParser(prog="python -m danceestim.sim.distributed", description=main.__doc__)
    p.add_argument("--coordinator", default=None, help="host:port of process 0 (default: JAX_COORDINATOR_ADDRESS)")
    p.add_argument("--num-processes", type=int, default=None)
    p.add_argument("--process-id", type=int, default=None)
    p.add_argument("--local-devices", type=int, default=None, help="CPU devices of this process")
    p.add_argument("--subjects", default="A,B,C", help="comma-separated subject names")
    p.add_argument("--sequences", default="paper", help="'paper' or step sequences, e.g. 'CCL,NT;CCR,RT'")
    p.add_argument("--trials", type=int, default=15)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--decimate", type=int, default=10)
    p.add_argument("--chunk-size", type=int, default=256, help="worlds per compiled call (all processes)")
    p.add_argument("--out", default=None, help="Dataset file (.npz) to write")
    p.add_argument("--all-write", action="store_true", help="every process writes OUT with .<process id> inserted")
    a = p.parse_args(argv)
    if a.local_devices is not None:
        jax.config.update("jax_num_cpu_devices", a.local_devices)
    if (a.coordinator, a.num_processes, a.process_id) != (None, None, None):
        initialize(a.coordinator, a.num_processes, a.process_id)

    seqs = PAPER_SEQUENCES if a.sequences == "paper" else [s.split(",") for s in a.sequences.split(";")]
    ds = sim.simulate(a.subjects.split(","), seqs, a.trials, key=jax.random.key(a.seed), decimate=a.decimate,
                     chunk_size=a.chunk_size)
    rank = jax.process_index()
    print(f"process {rank}/{jax.process_count()}: {ds.n_rollouts} dances on {jax.device_count()} devices "
          f"({jax.local_device_count()} here)", flush=True)
    if a.out and (a.all_write or rank == 0):
        out = pathlib.Path(a.out)
        ds.save(out.with_suffix(f".{rank}{out.suffix}") if a.all_write else out)
    if jax.process_count() > 1:
        shutdown()


if __name__ == "__main__":
    main()
