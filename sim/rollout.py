"""Batched dance rollouts: ``jit(vmap(scan(step)))`` over worlds in MJX, or plain MuJoCo.

One world = one dance (subject x step sequence x trial). Its trial parameters are batched
data; the model is static, and so is its :class:`sim.model.Geometry` (hold site, upper-body
centre of mass), read from the compiled MJCF. Each physics step (1 kHz):

1. the leader's hand rest pose at ``t`` (``human.hand_target``) and the robot's reference
   velocity (``human.reference_pose``, differentiated);
2. the coupling wrench from the robot's state -> ``xfrc_applied`` of the upper body;
3. the Motion Generator's velocity command from the last F/T reading -> ``ctrl``;
4. ``mjx.step`` from the MJX stages this model needs (``_mjx_step``: ``fwd_position ->
   fwd_velocity -> fwd_actuation -> fwd_acceleration -> sensor_acc -> euler``; no constraint
   rows, so no solver), on the model with MJX's cheap options (:func:`sim.model.for_mjx`).
   Only the physics state and the sensor reading are carried from step to step.

F/T is recorded as the mean over blocks of ``decimate`` physics steps (``decimate = 1``:
raw 1 kHz). Sensor noise (white, per 1 kHz sample) is added after the scan, scaled by
``1/sqrt(decimate)`` as averaging would. Worlds run in chunks of ``chunk_size`` (memory stays
bounded, one compile for all chunks); a progress bar shows the chunks.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from functools import partial
from types import ModuleType
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jax import lax
from jaxtyping import Array, Float, Int, PRNGKeyArray

from danceestim.data import Dataset
from danceestim.knowledge import Step, check_sequence, follower_pose
from danceestim.shapes import ArrayLike
from danceestim.validation import check_int
from sim import controller, human
from sim._shapes import Scalar, WorldKeys
from sim.model import Geometry, for_mjx, geometry, ids, mj_model, mjx_model

__all__ = ["simulate", "WorldPlan", "plan_worlds", "run_worlds"]

TAIL_S = 0.5  # seconds simulated after the last step ends
BUCKET_S = 2.0  # padded dance length is rounded up to a multiple of this (fewer compiles)
BACKENDS = ("mjx", "native")

Subjects = str | human.Subject | Sequence[str | human.Subject]
Sequences = Mapping[str, Sequence[Step | str | int]] | Sequence[Sequence[Step | str | int]]


# ----------------------------------------------------------------------------- one world, one step


def _targets(
    geom: Geometry, tp: human.TrialParams, t: Scalar
) -> tuple[Float[Array, " 3"], Float[Array, " 3"], Float[Array, " 3"], Float[Array, " 3"]]:
    """The hands' rest pose and velocity and the robot's reference pose and velocity at ``t``."""
    hand_pose, hand_vel = human.hand_target(geom, tp, t)
    ref_pose, ref_vel = jax.jvp(lambda tt: human.reference_pose(tp, tt), (t,), (jnp.ones_like(t),))
    return hand_pose, hand_vel, ref_pose, ref_vel


@partial(jax.jit, static_argnums=0)
def _targets_over_time(
    geom: Geometry, tp: human.TrialParams, ts: Float[Array, " T"]
) -> tuple[Float[Array, "T 3"], Float[Array, "T 3"], Float[Array, "T 3"], Float[Array, "T 3"]]:
    return jax.vmap(partial(_targets, geom, tp))(ts)


def _control(
    xp: ModuleType,
    geom: Geometry,
    hand_pose: Float[ArrayLike, " 3"],
    hand_vel: Float[ArrayLike, " 3"],
    ref_pose: Float[ArrayLike, " 3"],
    ref_vel: Float[ArrayLike, " 3"],
    qpos: Float[ArrayLike, " 3"],
    qvel: Float[ArrayLike, " 3"],
    sensor: Float[ArrayLike, " D"],
    stiffness: Scalar,
    damping: Scalar,
) -> tuple[Float[ArrayLike, " 6"], Float[ArrayLike, " 3"]]:
    """The upper body's ``xfrc_applied`` row and the base's ``ctrl`` (the upper body's centre
    of mass sits on the base's yaw axis at ``geom.upper_com_height``)."""
    com = xp.stack([qpos[0], qpos[1], geom.upper_com_height + 0.0 * qpos[0]])
    wrench = controller.coupling_wrench(xp, geom, hand_pose, hand_vel, qpos[:3], qvel[:3], stiffness, damping, com)
    ctrl = controller.motion_generator(xp, ref_pose, ref_vel, sensor, qpos[:3])
    return wrench, ctrl


def _mjx_step(m, d):
    """One physics step: ``mjx.step`` for a model without constraint rows, from the MJX stages
    it needs, ``fwd_position -> fwd_velocity -> fwd_actuation -> fwd_acceleration ->
    sensor_acc -> euler``.

    ``mjx.forward`` runs the same stages plus ``sensor_pos``/``sensor_vel`` (skipped here when
    the model has no position/velocity-stage sensors: this one has force and torque only,
    acceleration-stage ones) and returns before the constraint solver and ``sensor_acc`` when
    there are no constraint rows, hence the explicit ``sensor_acc`` (the F/T sensor would read
    0). MJX's own code relies on implicit rank promotion, so it is traced with it allowed (our
    code around it is checked with it raised).
    """
    from mujoco import mjx

    if d._impl.efc_J.shape[0] or m.opt.integrator != mujoco.mjtIntegrator.mjINT_EULER:
        raise ValueError("the MJX step is built for models without constraint rows, integrated with Euler")
    needs = {int(x) for x in np.asarray(m.sensor_needstage)}
    stages = [mjx.fwd_position, mjx.sensor_pos, mjx.fwd_velocity, mjx.sensor_vel, mjx.fwd_actuation,
              mjx.fwd_acceleration, _qacc_smooth, mjx.sensor_acc, mjx.euler]
    if int(mujoco.mjtStage.mjSTAGE_POS) not in needs:
        stages.remove(mjx.sensor_pos)
    if int(mujoco.mjtStage.mjSTAGE_VEL) not in needs:
        stages.remove(mjx.sensor_vel)
    with jax.numpy_rank_promotion("allow"):
        for stage in stages:
            with jax.named_scope(stage.__name__):  # names the stage's ops in jax.profiler traces
                d = stage(m, d)
    return d


def _qacc_smooth(m, d):
    """What ``mjx.forward`` does after ``fwd_acceleration`` when there are no constraint rows."""
    return d.replace(qacc=d.qacc_smooth)


def _mjx_init(m, qpos3):
    from mujoco import mjx

    with jax.numpy_rank_promotion("allow"):
        d = mjx.make_data(m)
        d = d.replace(qpos=d.qpos.at[:3].set(qpos3))
        return mjx.sensor_acc(m, mjx.forward(m, d))


class _PhysState(NamedTuple):
    """What one physics step needs of the last (a model without constraints, mocap bodies or
    plugins): MuJoCo's physics state and the sensor reading the controller uses. Everything
    else in ``mjx.Data`` is recomputed from it every step, so only this is carried through the
    scan and XLA drops whatever the step computes that nothing reads."""

    qpos: Float[Array, " nq"]
    qvel: Float[Array, " nv"]
    act: Float[Array, " na"]
    sensordata: Float[Array, " nsensordata"]


def _rollout_one(
    m, tp: human.TrialParams, noise_key: PRNGKeyArray, *, n_blocks: int, decimate: int, geom: Geometry
) -> Float[Array, "F D"]:
    """One world's recorded F/T (``F = n_blocks`` samples, noise added), in MJX."""
    from mujoco import mjx

    upper = ids()["upper"]
    dt = m.opt.timestep
    d = _mjx_init(m, follower_pose(tp.start_poses[0]))
    with jax.numpy_rank_promotion("allow"):
        blank = mjx.make_data(m)  # constants: every field the step reads but the state is overwritten first

    def phys(carry, i):
        s, filt = carry
        t = i.astype(jnp.float32) * dt
        with jax.named_scope("leader"):
            hp, hv, rp, rv = _targets(geom, tp, t)
        with jax.named_scope("controller"):
            filt = controller.filter_sensor(filt, s.sensordata[:6], dt)
            wrench, ctrl = _control(jnp, geom, hp, hv, rp, rv, s.qpos, s.qvel, filt, tp.stiffness, tp.damping)
        d = _mjx_step(m, blank.replace(qpos=s.qpos, qvel=s.qvel, act=s.act, ctrl=ctrl,
                                       xfrc_applied=blank.xfrc_applied.at[upper].set(wrench)))
        return (_PhysState(d.qpos, d.qvel, d.act, d.sensordata), filt), d.sensordata[:6]

    def block(carry, b):
        carry, s = lax.scan(phys, carry, b * decimate + jnp.arange(decimate))
        return carry, jnp.mean(s, axis=0)

    state = _PhysState(d.qpos, d.qvel, d.act, d.sensordata)
    _, out = lax.scan(block, (state, d.sensordata[:6]), jnp.arange(n_blocks))
    noise = jax.random.normal(noise_key, out.shape, out.dtype) * tp.sensor_noise / jnp.sqrt(float(decimate))
    return out + noise


# XLA:CPU compile options for the rollout, measured on this model (jax.profiler, 2-core host):
# * YNNPACK fusions off: on by default in this jaxlib, they ran the step's tiny per-world
#   reductions (e.g. ``[W, 3, 6] -> [W, 6]``) at ~0.3 ms a call, a third of the whole step;
# * the legacy elemental emitters instead of the fusion emitters: 20-30 % faster on the
#   hundreds of small fusions of a step (float32 round-off differs, ~1e-5 N on the F/T).
XLA_CPU_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": "", "xla_cpu_use_fusion_emitters": False}


@functools.lru_cache(maxsize=None)
def _compiler_options() -> dict:
    """Those of :data:`XLA_CPU_OPTIONS` that this XLA knows, where the backend is the CPU."""
    if jax.default_backend() != "cpu":
        return {}
    known = {}
    for name, value in XLA_CPU_OPTIONS.items():
        try:
            jax.jit(lambda x: x + 1, compiler_options={name: value}).lower(jnp.zeros(1)).compile()
        except Exception:  # noqa: BLE001 -- an XLA without the option: its default
            continue
        known[name] = value
    return known


def _rollout_batch_impl(
    m, tps: human.TrialParams, keys: WorldKeys, n_blocks: int, decimate: int, geom: Geometry
) -> Float[Array, "W F D"]:
    one = partial(_rollout_one, n_blocks=n_blocks, decimate=decimate, geom=geom)
    return jax.vmap(one, in_axes=(None, 0, 0))(m, tps, keys)


@functools.lru_cache(maxsize=None)
def _batch_runner():
    return jax.jit(_rollout_batch_impl, static_argnames=("n_blocks", "decimate", "geom"),
                   compiler_options=_compiler_options())


def _rollout_batch(
    m, tps: human.TrialParams, keys: WorldKeys, n_blocks: int, decimate: int, geom: Geometry
) -> Float[Array, "W F D"]:
    """One ``jit(vmap)`` over worlds. ``m``: the MJX model, passed as data (made outside any
    trace), shared by all worlds; ``geom``: its geometry, static (constants of the compiled
    program)."""
    return _batch_runner()(m, tps, keys, n_blocks=n_blocks, decimate=decimate, geom=geom)


LOCAL_BATCH = 256  # worlds per vmapped group inside a device (lax.map): measured at 1,024 worlds on 2
# host devices, 256 and 512 ran ~10 % faster than 128 and 64 (the per-op cost is shared by more worlds)


def _sharded_runner(n_blocks: int, decimate: int, geom: Geometry, local_batch: int):
    """``shard_map`` over every device (``jax.devices()``): the host's devices
    (``--xla_force_host_platform_device_count``) and, after ``jax.distributed.initialize``, the
    other processes' too (:mod:`sim.distributed`)."""
    from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

    mesh = Mesh(np.array(jax.devices()), ("w",))
    one = partial(_rollout_one, n_blocks=n_blocks, decimate=decimate, geom=geom)

    def local(m, tps, keys):
        return lax.map(lambda a: one(m, a[0], a[1]), (tps, keys), batch_size=local_batch)

    fn = jax.jit(jax.shard_map(local, mesh=mesh, in_specs=(P(), P("w"), P("w")), out_specs=P("w"), check_vma=False),
                 compiler_options=_compiler_options())
    rep, part = NamedSharding(mesh, P()), NamedSharding(mesh, P("w"))
    if jax.process_count() == 1:
        return lambda m, tps, keys: fn(jax.device_put(m, rep), jax.device_put(tps, part), jax.device_put(keys, part))
    from jax.experimental import multihost_utils

    def run(m, tps, keys):  # every process holds all inputs: each puts its own devices' slices, then all gather
        out = fn(_global(m, rep), _global(tps, part), _global(keys, part))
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


@functools.lru_cache(maxsize=None)
def _process_mjx_model():
    """:func:`sim.model.mjx_model` on this process's first device (``mjx.put_model`` puts it on
    ``jax.devices()[0]``: under ``jax.distributed``, process 0's device, which the others cannot
    read)."""
    from mujoco import mjx

    return mjx.put_model(for_mjx(mj_model()), device=jax.local_devices()[0])


_RUNNERS: dict = {}


def run_worlds(tps: human.TrialParams, keys: WorldKeys, n_blocks: int, decimate: int) -> Float[Array, "W F D"]:
    """F/T of a batch of worlds (``F = n_blocks`` samples each) on every host device available.

    Args:
        tps: the worlds' trial parameters, stacked (``W`` leading on every field).
        keys: one sensor-noise key per world.
        n_blocks: recorded samples per world.
        decimate: physics steps per recorded sample.

    With several CPU devices (set ``XLA_FLAGS=--xla_force_host_platform_device_count=N``
    before JAX starts; the CLI does) the worlds are split over them with ``shard_map``, in
    groups of :data:`LOCAL_BATCH` per device; otherwise one ``jit(vmap)``. Under
    ``jax.distributed`` (:mod:`sim.distributed`) the devices are every process's: each process
    passes the same worlds, simulates its own devices' share and gets all of them back (an
    all-gather). The model is the packaged one (:func:`sim.model.mjx_model`) with its
    :func:`sim.model.geometry`.
    """
    m, geom = (mjx_model() if jax.process_count() == 1 else _process_mjx_model()), geometry()
    n_dev = jax.device_count()  # every process's (jax.distributed); the host's otherwise
    w = jax.tree.leaves(tps)[0].shape[0]
    if n_dev > 1 and w % n_dev == 0:
        key = (n_blocks, decimate, n_dev, geom, LOCAL_BATCH)
        if key not in _RUNNERS:
            _RUNNERS[key] = _sharded_runner(n_blocks, decimate, geom, LOCAL_BATCH)
        return _RUNNERS[key](m, tps, keys)
    return _rollout_batch(m, tps, keys, n_blocks, decimate, geom)


def _rollout_native(
    tp: human.TrialParams, noise_key: PRNGKeyArray, *, n_blocks: int, decimate: int
) -> Float[np.ndarray, "F D"]:
    """The same rollout on plain MuJoCo (float64), one ``mj_step`` at a time."""
    import mujoco

    model, geom = mj_model(), geometry()
    data = mujoco.MjData(model)
    upper = ids(model)["upper"]
    n = n_blocks * decimate
    ts = jnp.arange(n, dtype=jnp.float32) * model.opt.timestep
    hp, hv, rp, rv = (np.asarray(a, np.float64) for a in _targets_over_time(geom, tp, ts))
    data.qpos[:3] = np.asarray(follower_pose(tp.start_poses[0]), np.float64)
    mujoco.mj_forward(model, data)
    k, c = float(tp.stiffness), float(tp.damping)
    out = np.zeros((n, 6))
    filt = data.sensordata[:6].copy()
    dt = model.opt.timestep
    for i in range(n):
        filt = controller.filter_sensor(filt, data.sensordata[:6], dt)
        wrench, ctrl = _control(np, geom, hp[i], hv[i], rp[i], rv[i], data.qpos, data.qvel, filt, k, c)
        data.xfrc_applied[upper] = wrench
        data.ctrl[:] = ctrl
        mujoco.mj_step(model, data)
        out[i] = data.sensordata[:6]
    out = out.reshape(n_blocks, decimate, 6).mean(1)
    noise = np.asarray(jax.random.normal(noise_key, out.shape, jnp.float32)) * float(tp.sensor_noise) / np.sqrt(decimate)
    return out + noise


# ----------------------------------------------------------------------------- planning


class WorldPlan(NamedTuple):
    """Every world of a simulation, in order: subject-major, then sequence, then trial.

    Attributes:
        subjects: the leaders.
        sequences: the step sequences (step values).
        trials: every world's trial parameters, ``W`` leading on every field, padded to the
            longest sequence (world ``w`` is ``jax.tree.map(lambda x: x[w], trials)``).
        noise_keys: per world, its sensor-noise key.
        subject, sequence, trial: per world, its subject and sequence (indices into
            ``subjects``/``sequences``) and its trial number.
    """

    subjects: list[human.Subject]
    sequences: list[tuple[int, ...]]
    trials: human.TrialParams
    noise_keys: WorldKeys
    subject: Int[np.ndarray, " W"]
    sequence: Int[np.ndarray, " W"]
    trial: Int[np.ndarray, " W"]


def _resolve_subjects(subjects: Subjects) -> list[human.Subject]:
    if isinstance(subjects, (str, human.Subject)):
        subjects = [subjects]
    out = []
    for s in subjects:
        if isinstance(s, human.Subject):
            out.append(s.check())
        elif isinstance(s, str) and s in human.SUBJECTS:
            out.append(human.SUBJECTS[s])
        else:
            raise ValueError(f"unknown subject {s!r}; known: {', '.join(human.SUBJECTS)} or a sim.Subject")
    if not out:
        raise ValueError("no subjects given")
    return out


def _resolve_sequences(sequences: Sequences) -> list[tuple[int, ...]]:
    if isinstance(sequences, Mapping):
        sequences = list(sequences.values())
    seqs = [tuple(int(s) for s in check_sequence(seq)) for seq in sequences]
    if not seqs:
        raise ValueError("no step sequences given")
    return seqs


PLAN_CHUNK = 1024  # worlds per compiled draw call: one compile per padded sequence length, any number of worlds


@partial(jax.jit, static_argnames=("k_max",))
def _draw_worlds(
    key: PRNGKeyArray, subject: Int[Array, " W"], sequence: Int[Array, " W"], trial: Int[Array, " W"], k_max: int
) -> tuple[human.TrialNormals, WorldKeys]:
    """Every world's normal draws and sensor-noise key in one call: world ``(i, j, trial)``'s
    key is ``fold_in`` of ``i``, ``j`` and ``trial``, split into its trial and noise keys.

    ``lax.map`` over worlds, not ``vmap``: the same draws bit for bit, but vmap's ``(W, K)``
    threefry took ~3 s to compile on the host where the per-world loop takes ~0.9 s (measured),
    and at ~10 us a world the run is small beside either."""

    def one(world):
        i, j, tr = world
        wk = jax.random.fold_in(jax.random.fold_in(jax.random.fold_in(key, i), j), tr)
        k_trial, k_noise = jax.random.split(wk)
        return human.trial_normals(k_trial, k_max), k_noise

    return lax.map(one, (subject, sequence, trial))


def plan_worlds(subjects: Subjects, sequences: Sequences, n_trials: int, *, key: PRNGKeyArray) -> WorldPlan:
    """Trial parameters of every world (subject-major, then sequence, then trial).

    The random draws are jitted calls of :data:`PLAN_CHUNK` worlds each (compiled once per
    longest-sequence length, one transfer to the host for all of them); the rest is vectorised
    NumPy, with each sequence's start poses computed once. World ``w`` is exactly what :func:`sim.human.draw_trial` draws
    from its key.

    Args:
        subjects, sequences, n_trials: as for :func:`simulate`.
        key: PRNG key; world ``(i, j, trial)`` draws from ``fold_in`` of subject ``i``,
            sequence ``j`` and the trial, split into its trial and sensor-noise keys.
    """
    subs = _resolve_subjects(subjects)
    seqs = _resolve_sequences(sequences)
    n_trials = check_int("n_trials", n_trials, lo=1)
    k_max = max(len(s) for s in seqs)
    i, j, tr = (x.ravel().astype(np.int32) for x in np.indices((len(subs), len(seqs), n_trials)))
    w = i.shape[0]
    pad = lambda x: np.pad(x, (0, -w % PLAN_CHUNK))  # noqa: E731  (a world's draws do not depend on the others)
    chunks = [_draw_worlds(key, *(x[a : a + PLAN_CHUNK] for x in (pad(i), pad(j), pad(tr))), k_max)
              for a in range(0, w, PLAN_CHUNK)]  # dispatched asynchronously, fetched once
    z = jax.tree.map(lambda *x: np.concatenate(x)[:w], *jax.device_get([c[0] for c in chunks]))
    noise_keys = jnp.concatenate([c[1] for c in chunks])[:w] if len(chunks) > 1 else chunks[0][1][:w]
    trials = human.trials_from_normals(subs, seqs, i, j, human.TrialNormals(*z))
    return WorldPlan(subs, seqs, trials, noise_keys, i, j, tr)


# ----------------------------------------------------------------------------- simulate


def simulate(subjects: Subjects, sequences: Sequences, n_trials: int, *, key: PRNGKeyArray, backend: str = "mjx",
             decimate: int = 10, chunk_size: int = 256, progress: bool | None = None) -> Dataset:
    """Simulate dances of ``subjects`` x ``sequences`` x ``n_trials`` and record the F/T sensor.

    Args:
        subjects: names from ``sim.SUBJECTS`` ("A", "B", "C") or ``sim.Subject`` objects.
        sequences: step sequences (lists of Steps or names), or a dict of them.
        n_trials: trials per subject and sequence, each with its own variation.
        key: PRNG key (every world folds in its subject, sequence and trial).
        backend: "mjx" (batched, jit) or "native" (``mujoco.mj_step`` loop, for parity checks).
        decimate: physics steps per recorded sample (10 -> 100 Hz; 1 -> raw 1 kHz).
        chunk_size: worlds per compiled MJX call.
        progress: show a progress bar (default: when more than one chunk).

    Returns:
        A :class:`danceestim.data.Dataset`, one rollout per world in :func:`plan_worlds`' order.
    """
    decimate, chunk_size = _check_options(backend, decimate, chunk_size)
    plan = plan_worlds(subjects, sequences, n_trials, key=key)
    rate = 1.0 / (float(mj_model().opt.timestep) * decimate)
    n_blocks = _recorded_length(plan, rate)
    forces = _run_chunks(plan, n_blocks, decimate, backend=backend, chunk_size=chunk_size, progress=progress)
    return _dataset(plan, forces, rate, key=key, backend=backend, decimate=decimate)


def _check_options(backend: str, decimate: int, chunk_size: int) -> tuple[int, int]:
    if backend not in BACKENDS:
        raise ValueError(f"backend must be 'mjx' or 'native', got {backend!r}")
    return check_int("decimate", decimate, lo=1), check_int("chunk_size", chunk_size, lo=1)


def _recorded_length(plan: WorldPlan, rate: float) -> int:
    """Samples every world records: the longest dance plus ``TAIL_S``, rounded up to a multiple
    of ``BUCKET_S`` (one compiled length for many datasets)."""
    ends = np.asarray(plan.trials.start_times[:, -1]).astype(np.float64)
    total_s = BUCKET_S * np.ceil((ends.max() + TAIL_S) / BUCKET_S)
    return int(round(total_s * rate))


def _run_chunks(plan: WorldPlan, n_blocks: int, decimate: int, *, backend: str, chunk_size: int,
                progress: bool | None) -> Float[np.ndarray, "W F D"]:
    """Every world's F/T: ``chunk_size`` worlds per compiled MJX call (padded to one width, so
    one compile), or one native rollout at a time; a progress bar over the chunks."""
    from tqdm.auto import tqdm

    r = plan.subject.shape[0]
    forces = np.zeros((r, n_blocks, 6), np.float32)
    size = chunk_size if backend == "mjx" else 1
    chunks = [list(range(a, min(a + size, r))) for a in range(0, r, size)]
    width = min(chunk_size, r)
    width += (-width) % jax.device_count()  # split evenly over the devices (of every process)
    show = ((len(chunks) > 1) if progress is None else progress) and jax.process_index() == 0
    with tqdm(total=r, desc=f"simulate ({backend})", unit="dance", disable=not show) as bar:
        for idx in chunks:
            if backend == "mjx":
                pad = np.array(idx + [idx[-1]] * (width - len(idx)))
                batch = jax.tree.map(lambda x: x[pad], plan.trials)
                forces[idx] = np.asarray(run_worlds(batch, plan.noise_keys[pad], n_blocks, decimate))[: len(idx)]
            else:
                w = idx[0]
                tp = jax.tree.map(lambda x: x[w], plan.trials)
                forces[w] = _rollout_native(tp, plan.noise_keys[w], n_blocks=n_blocks, decimate=decimate)
            bar.update(len(idx))
    return forces


def _key_words(key: PRNGKeyArray) -> list[int]:
    """The key's raw words (typed keys unwrapped), for the dataset's metadata."""
    raw = jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else key
    return np.asarray(raw).ravel().tolist()


def _dataset(plan: WorldPlan, forces: Float[np.ndarray, "W F D"], rate: float, *, key: PRNGKeyArray, backend: str,
             decimate: int) -> Dataset:
    """The recorded dances with their labels: steps, boundaries (in samples) and lengths."""
    n_blocks = forces.shape[1]
    seqs = plan.sequences
    n = np.asarray(plan.trials.n_steps).astype(np.int64)[:, None]
    k = np.arange(plan.trials.steps.shape[1])
    steps = np.where(k < n, np.asarray(plan.trials.steps), -1).astype(np.int32)
    on_time = np.round(np.asarray(plan.trials.start_times) * rate).astype(np.int32)  # float32 * rate, as per world
    bounds = np.where(np.arange(on_time.shape[1]) <= n, on_time, -1).astype(np.int32)
    n_samples = np.minimum(n_blocks, np.take_along_axis(bounds, n, 1)[:, 0] + round(TAIL_S * rate)).astype(np.int32)
    key_data = _key_words(key)
    return Dataset(
        forces=forces, n_samples=n_samples, steps=steps, boundaries=bounds,
        subject=plan.subject.astype(np.int32), trial=plan.trial.astype(np.int32),
        rate_hz=rate, subject_names=tuple(s.name for s in plan.subjects), seed=int(key_data[-1]),
        meta={"backend": backend, "decimate": decimate, "sequence": plan.sequence.tolist(),
              "sequences": [list(s) for s in seqs], "key": key_data,
              "subjects": {s.name: {f: getattr(s, f) for f in human._FIELDS} for s in plan.subjects}},
    )
