"""The physics of a dance: one 1 kHz step, one world's open-loop rollout, and batches of them.

One world = one dance (subject x step sequence x trial). Its trial parameters are batched
data; the model is static, and so is its :class:`sim.model.Geometry` (hold site, upper-body
centre of mass), read from the compiled MJCF. Each physics step (1 kHz):

1. the leader's hand rest pose at ``t`` (``human.hand_target``) and the robot's reference
   velocity (``human.reference_pose``, differentiated);
2. the coupling wrench from the robot's state -> ``xfrc_applied`` of the upper body
   (:func:`control`);
3. the Motion Generator's velocity command from the last F/T reading -> ``ctrl``;
4. ``mjx.step`` from the MJX stages this model needs (:func:`mjx_step`: ``fwd_position ->
   fwd_velocity -> fwd_actuation -> fwd_acceleration -> sensor_acc -> euler``; no constraint
   rows, so no solver), on the model with MJX's cheap options (:func:`sim.model.for_mjx`).
   Only the physics state and the sensor reading are carried from step to step
   (:class:`PhysState`).

Every dance starts with a lead-in measure (``human.lead_in_step`` of its first step, known to
the robot) from rest at ``t = 0`` (:func:`start_pose`): recorded, before the Dataset's
``boundaries[0]``, but not one of its steps, so its first transition is entered from steady
dancing.

F/T is recorded as the mean over blocks of ``decimate`` physics steps (``decimate = 1``:
raw 1 kHz). Sensor noise (white, per 1 kHz sample) is added after the scan, scaled by
``1/sqrt(decimate)`` as averaging would. :func:`run_worlds` runs a batch (``jit(vmap(scan))``
over worlds, or ``shard_map`` over devices, :mod:`sim.parallel`); :func:`rollout_native` is
the same rollout on plain MuJoCo, one ``mujoco.mj_step`` at a time (the reference of parity
checks).

Imports: JAX, MuJoCo (MJX through :func:`sim.model.mjx`), NumPy, ``danceestim`` (the
Knowledge's poses) and :mod:`sim.controller`, :mod:`sim.human`, :mod:`sim.model`,
:mod:`sim.parallel`; not the robot's estimator (:mod:`sim.closed_loop` builds on this module).
"""

from __future__ import annotations

import functools
from functools import partial
from types import ModuleType
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jax import lax
from jaxtyping import Array, Float, PRNGKeyArray

from danceestim.knowledge import follower_pose
from danceestim.shapes import ArrayLike
from danceestim.sim import controller, human
from danceestim.sim._shapes import Scalar, WorldKeys
from danceestim.sim.model import Geometry, geometry, ids, mj_model
from danceestim.sim.model import mjx as load_mjx
from danceestim.sim.parallel import LOCAL_BATCH, compiler_options, device_model, shard_worlds, splits

__all__ = [
    "PhysState",
    "batch_runner",
    "control",
    "mjx_init",
    "mjx_step",
    "rollout_native",
    "run_worlds",
    "start_pose",
]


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


def control(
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
    of mass sits on the base's yaw axis at ``geom.upper_com_height``); ``xp``: ``jax.numpy``
    (MJX) or ``numpy`` (the native loop)."""
    com = xp.stack([qpos[0], qpos[1], geom.upper_com_height + 0.0 * qpos[0]])
    wrench = controller.coupling_wrench(xp, geom, hand_pose, hand_vel, qpos[:3], qvel[:3], stiffness, damping, com)
    ctrl = controller.motion_generator(xp, ref_pose, ref_vel, sensor, qpos[:3])
    return wrench, ctrl


def mjx_step(m, d):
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
    mjx = load_mjx()

    if _constraint_rows(d) or m.opt.integrator != mujoco.mjtIntegrator.mjINT_EULER:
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


def _constraint_rows(d) -> int:
    """How many constraint rows MJX made room for in ``d`` (static: the first dimension of the
    constraint Jacobian ``efc_J``, ``[nefc, nv]``).

    MJX's public ``Data`` has no field for it: the constraint arrays live in the
    implementation's part, ``d._impl`` (``DataJAX``), where MJX's own deprecation warning for
    ``Data.efc_J`` sends its readers (checked with mujoco and mujoco-mjx 4.1.0). Data of
    another implementation (``d.impl``: C++, Warp), or of a version that moved the field, is
    refused with a ``TypeError`` that says so.
    """
    efc_j = getattr(getattr(d, "_impl", None), "efc_J", None)
    if efc_j is None:
        raise TypeError(f"the MJX step needs MJX Data of the JAX implementation, with its constraint Jacobian "
                        f"in Data._impl.efc_J (got {type(d).__name__} of implementation {getattr(d, 'impl', None)})")
    return efc_j.shape[0]


def _qacc_smooth(m, d):
    """What ``mjx.forward`` does after ``fwd_acceleration`` when there are no constraint rows."""
    return d.replace(qacc=d.qacc_smooth)


def start_pose(tp: human.TrialParams) -> Float[Array, " 3"]:
    """Where the robot stands at ``t = 0``, at rest: the follower pose where the lead-in starts."""
    return follower_pose(tp.lead_in_pose)


def mjx_init(m, qpos3):
    """MJX data of the robot at rest at ``qpos3`` (x, y, yaw), forward-computed, the sensor read."""
    mjx = load_mjx()

    with jax.numpy_rank_promotion("allow"):
        d = mjx.make_data(m)
        d = d.replace(qpos=d.qpos.at[:3].set(qpos3))
        return mjx.sensor_acc(m, mjx.forward(m, d))


class PhysState(NamedTuple):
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
    mjx = load_mjx()

    upper = ids()["upper"]
    dt = m.opt.timestep
    d = mjx_init(m, start_pose(tp))
    with jax.numpy_rank_promotion("allow"):
        blank = mjx.make_data(m)  # constants: every field the step reads but the state is overwritten first

    def phys(carry, i):
        s, filt = carry
        t = i.astype(jnp.float32) * dt
        with jax.named_scope("leader"):
            hp, hv, rp, rv = _targets(geom, tp, t)
        with jax.named_scope("controller"):
            filt = controller.filter_sensor(filt, s.sensordata[:6], dt)
            wrench, ctrl = control(jnp, geom, hp, hv, rp, rv, s.qpos, s.qvel, filt, tp.stiffness, tp.damping)
        d = mjx_step(m, blank.replace(qpos=s.qpos, qvel=s.qvel, act=s.act, ctrl=ctrl,
                                      xfrc_applied=blank.xfrc_applied.at[upper].set(wrench)))
        return (PhysState(d.qpos, d.qvel, d.act, d.sensordata), filt), d.sensordata[:6]

    def block(carry, b):
        carry, s = lax.scan(phys, carry, b * decimate + jnp.arange(decimate))
        return carry, jnp.mean(s, axis=0)

    state = PhysState(d.qpos, d.qvel, d.act, d.sensordata)
    _, out = lax.scan(block, (state, d.sensordata[:6]), jnp.arange(n_blocks))
    noise = jax.random.normal(noise_key, out.shape, out.dtype) * tp.sensor_noise / jnp.sqrt(float(decimate))
    return out + noise


# ----------------------------------------------------------------------------- batches of worlds


def _rollout_batch_impl(
    m, tps: human.TrialParams, keys: WorldKeys, n_blocks: int, decimate: int, geom: Geometry
) -> Float[Array, "W F D"]:
    one = partial(_rollout_one, n_blocks=n_blocks, decimate=decimate, geom=geom)
    return jax.vmap(one, in_axes=(None, 0, 0))(m, tps, keys)


@functools.cache
def batch_runner():
    """The open loop on one device: ``jit(vmap)`` over worlds, compiled with
    :func:`sim.parallel.compiler_options`, called as ``runner(m, tps, keys, n_blocks=...,
    decimate=..., geom=...)`` (``m``: the MJX model, passed as data, shared by all worlds;
    ``tps``, ``keys``: as for :func:`run_worlds`; ``geom``: the model's geometry, static, the
    compiled program's constants). :func:`run_worlds` calls it where the batch is not split
    over devices."""
    return jax.jit(_rollout_batch_impl, static_argnames=("n_blocks", "decimate", "geom"),
                   compiler_options=compiler_options())


def _sharded_runner(n_blocks: int, decimate: int, geom: Geometry, local_batch: int):
    """The open loop over every device (:func:`sim.parallel.shard_worlds`)."""
    one = partial(_rollout_one, n_blocks=n_blocks, decimate=decimate, geom=geom)
    run = shard_worlds(lambda m, world: one(m, *world), local_batch)
    return lambda m, tps, keys: run(m, (tps, keys))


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
    groups of :data:`sim.parallel.LOCAL_BATCH` per device; otherwise one ``jit(vmap)``
    (:func:`batch_runner`). Under ``jax.distributed`` (:mod:`sim.distributed`) the devices are
    every process's: each process passes the same worlds, simulates its own devices' share and
    gets all of them back (an all-gather). The model is the packaged one
    (:func:`sim.model.mjx_model`) with its :func:`sim.model.geometry`.
    """
    m, geom = device_model(), geometry()
    w = jax.tree.leaves(tps)[0].shape[0]
    if splits(w):
        key = (n_blocks, decimate, jax.device_count(), geom, LOCAL_BATCH)
        if key not in _RUNNERS:
            _RUNNERS[key] = _sharded_runner(n_blocks, decimate, geom, LOCAL_BATCH)
        return _RUNNERS[key](m, tps, keys)
    return batch_runner()(m, tps, keys, n_blocks=n_blocks, decimate=decimate, geom=geom)


# ----------------------------------------------------------------------------- native MuJoCo


def rollout_native(
    tp: human.TrialParams, noise_key: PRNGKeyArray, *, n_blocks: int, decimate: int, qvel_out: np.ndarray | None = None
) -> Float[np.ndarray, "F D"]:
    """One world's rollout on plain MuJoCo (float64), one ``mj_step`` at a time, the same
    leader, controller, recording and sensor noise as in MJX; ``qvel_out``
    (``[n_blocks * decimate, 3]``, optional) receives the base's velocity after every step."""
    model, geom = mj_model(), geometry()
    data = mujoco.MjData(model)
    upper = ids(model)["upper"]
    n = n_blocks * decimate
    ts = jnp.arange(n, dtype=jnp.float32) * model.opt.timestep
    hp, hv, rp, rv = (np.asarray(a, np.float64) for a in _targets_over_time(geom, tp, ts))
    data.qpos[:3] = np.asarray(start_pose(tp), np.float64)
    mujoco.mj_forward(model, data)
    k, c = float(tp.stiffness), float(tp.damping)
    out = np.zeros((n, 6))
    filt = data.sensordata[:6].copy()
    dt = model.opt.timestep
    for i in range(n):
        filt = controller.filter_sensor(filt, data.sensordata[:6], dt)
        wrench, ctrl = control(np, geom, hp[i], hv[i], rp[i], rv[i], data.qpos, data.qvel, filt, k, c)
        data.xfrc_applied[upper] = wrench
        data.ctrl[:] = ctrl
        mujoco.mj_step(model, data)
        out[i] = data.sensordata[:6]
        if qvel_out is not None:
            qvel_out[i] = data.qvel[:3]
    out = out.reshape(n_blocks, decimate, 6).mean(1)
    z = np.asarray(jax.random.normal(noise_key, out.shape, jnp.float32))
    noise = z * float(tp.sensor_noise) / np.sqrt(decimate)
    return out + noise
