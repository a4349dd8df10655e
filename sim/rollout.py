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

Every dance starts with a lead-in measure (``human.lead_in_step`` of its first step, known to
the robot) from rest at ``t = 0``: recorded, before the Dataset's ``boundaries[0]``, but not one
of its steps, so its first transition is entered from steady dancing.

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

from danceestim import online
from danceestim.data import Dataset
from danceestim.metrics import summarize_closed_loop
from danceestim.knowledge import HOLD_DISTANCE, Decision, Step, candidate_table, check_sequence, compose, \
    follower_pose, step_pose
from danceestim.shapes import ArrayLike
from danceestim.validation import check_int, check_key
from danceestim.sim import controller, human
from danceestim.sim._shapes import Scalar, WorldKeys
from danceestim.sim.model import Geometry, for_mjx, geometry, ids, mj_model, mjx_model
from danceestim.sim.model import mjx as load_mjx

__all__ = ["SIM_VERSION", "simulate", "WorldPlan", "plan_worlds", "run_worlds", "ClosedLoop", "ClosedOut",
           "run_closed_worlds", "closed_loop_summary", "ON_ERROR", "DETECT_FORCE_N", "DETECT_ARM_S", "DETECT_DISARM_S"]

from danceestim.sim import SIM_VERSION  # noqa: E402  (the version lives where importing it is cheap)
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
    mjx = load_mjx()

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


def _start_pose(tp: human.TrialParams) -> Float[Array, " 3"]:
    """Where the robot stands at ``t = 0``, at rest: the follower pose where the lead-in starts."""
    return follower_pose(tp.lead_in_pose)


def _mjx_init(m, qpos3):
    mjx = load_mjx()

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
    mjx = load_mjx()

    upper = ids()["upper"]
    dt = m.opt.timestep
    d = _mjx_init(m, _start_pose(tp))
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


# ----------------------------------------------------------------------------- closed loop, one world

ON_ERROR = ("halt", "recover")
DETECT_FORCE_N = 150.0  # N: recover mode's wrong-step detector (|F_xy| of the recorded F/T), see run_closed_worlds
DETECT_ARM_S = 0.3  # s after the boundary: the detector is armed once the lead is released (0.25 s)
DETECT_DISARM_S = 0.8  # s before the next boundary it is disarmed: the next lead builds up from ~0.7 s before
_STAND = -1  # robot plan codes besides a step: standing with the reference frozen (STOP, halted, dance over)
_YIELD = -2  # recover mode after a STOP: standing and yielding (reference = measured pose, pure admittance)
_NOT_REACHED = int(Decision.NOT_REACHED)
_HOLD_INV = (HOLD_DISTANCE, 0.0, -float(np.pi))  # leader pose = compose(follower pose, _HOLD_INV)


class ClosedLoop(NamedTuple):
    """Per-world inputs of a closed-loop rollout besides its trial parameters (``W`` leading
    when batched).

    Attributes:
        bounds: ``[K + 1]`` int32, the recorded sample at which each step starts (the
            Dataset's ``boundaries``: ``round(start_times * rate)``). The robot times its
            boundaries by the music (the nominal ``start_times``) and decides at the first
            sample it can: when sample ``bounds[k] - 1`` is recorded.
        subject: the world's subject index (picks a per-subject estimator's models).
    """

    bounds: Array  # int32 [K + 1] ([W, K + 1] batched)
    subject: Array  # int32 [] ([W])


class ClosedOut(NamedTuple):
    """What one closed-loop world returns (``W`` leading when batched).

    Attributes:
        forces: ``[F, 6]`` the recorded F/T (noise included: the stream the robot saw).
        force_xy: ``[F]`` per recorded sample, the peak ``|F_xy|`` (N) of the coupling force
            (the leader's hands on the robot) over its physics steps.
        decisions: ``[K - 1]`` the decision at the transition into step ``k + 1`` (a Step
            value, -1 STOP, -2 never reached).
        executed: ``[K]`` the step the robot executed (started) in each of the leader's step
            periods, -1 where it stood.
        detected: ``[K - 1]`` recover mode: the sample at which the robot found the step it
            executes after transition ``k`` wrong, -1 if never (always -1 in halt mode).
    """

    forces: Array
    force_xy: Array
    decisions: Array
    executed: Array
    detected: Array


class _Robot(NamedTuple):
    """The robot's own plan, carried through the scan: its current segment (the leader's step
    period ``k`` by the music), what it does in it, from where, and its estimator stream."""

    k: Array  # int32: segment = the boundary it started at
    step: Array  # int32: the step it executes, or _STAND / _YIELD
    pose: Array  # [3]: the leader-frame start pose of the segment (reference = follower of it)
    belief: Array  # int32: what it takes the leader's step of this segment to be (prev at the next boundary)
    alt: Array  # int32: its second guess (recover mode: what it believes after finding ``step`` wrong)
    halted: Array  # bool: halt protocol, the dance has ended
    next_step: Array  # int32: provisional next step (the decision one sample before the boundary)
    next_pose: Array  # [3]: and its start pose (the end pose of the current step)
    stream: online.Stream
    decisions: Array  # [K - 1]
    executed: Array  # [K]
    detected: Array  # [K - 1]


def _robot_reference(tp: human.TrialParams, robot: _Robot, t):
    """The robot's reference pose at ``t``: the follower pose of its own plan, ``compose(start
    pose, step_pose(executed step, phase))``, phase by the leader's nominal step period (the
    same arithmetic as ``human.leader_pose``, so a correct plan is today's reference).

    Past the nominal start of the next step but before its decision (when the rounded
    boundary sample falls after ``start_times[k + 1]``: at most half a sample) it runs the
    provisional next step, decided one sample earlier (almost always the same decision; a
    standstill there instead put ~1e-2 N of velocity step into the consistency with open
    loop)."""
    kn = jnp.minimum(robot.k + 1, tp.steps.shape[0])
    early = (robot.k + 1 < tp.n_steps) & (t >= tp.start_times[kn])
    k = jnp.where(early, kn, robot.k)
    step = jnp.where(early, robot.next_step, robot.step)
    pose = jnp.where(early, robot.next_pose, robot.pose)
    dur = jnp.maximum(tp.start_times[k + 1] - tp.start_times[k], 1e-6)
    phase = (t - tp.start_times[k]) / dur
    local = step_pose(jnp.maximum(step, 0), jnp.clip(phase, 0.0, 1.0))
    local = jnp.where(step >= 0, local, jnp.zeros_like(local))
    planned = compose(pose, local)
    return follower_pose(jnp.where(t < tp.start_times[0], human.lead_in_pose(tp, t), planned))  # the lead-in: known


def _at_boundary(core, tp, loop: ClosedLoop, robot: _Robot, b, qpos, recover: bool) -> _Robot:
    """At the start of recorded sample ``b``: if it is the next boundary ``k`` of the dance
    (``0 < k < n``), the robot ends its segment and starts the next one.

    It decides the next step from its stream (``prev`` = its belief of the step just danced),
    and starts it from the end pose of its own plan (recover mode, after standing: from its
    measured pose). Halt protocol: a STOP or a step other than the leader's ends the dance
    (the simulator's bookkeeping, not the robot's knowledge); the robot executes the wrong
    step or stands, and stands at every later boundary (decisions -2)."""
    kmax = tp.steps.shape[0]
    kn = robot.k + 1
    at = (kn < tp.n_steps) & (b == loop.bounds[jnp.minimum(kn, kmax)])
    moving = robot.step >= 0
    end = jnp.where(moving, compose(robot.pose, step_pose(jnp.maximum(robot.step, 0), 1.0)), robot.pose)
    d = online.core_decide(core, robot.stream, robot.belief, loop.subject).astype(jnp.int32)
    if recover:
        measured = compose(qpos, jnp.asarray(_HOLD_INV, qpos.dtype))
        start = jnp.where(robot.step == _YIELD, measured, end)
        lp = online.core_scores(core, robot.stream, robot.belief, loop.subject)  # the second guess
        order = jnp.argsort(-lp)
        cand = jnp.asarray(candidate_table()[1])[robot.belief]
        top1, top2 = cand[order[0]], cand[order[1]]
        dec = d
        new_step = jnp.where(d >= 0, d, _YIELD)
        belief = jnp.where(d >= 0, d, top1)
        alt = jnp.where(d >= 0, top2, top1)
        halted = robot.halted
    else:
        start = end
        live = ~robot.halted
        dec = jnp.where(live, d, _NOT_REACHED)
        new_step = jnp.where(live & (d >= 0), d, _STAND)
        belief = alt = new_step
        halted = robot.halted | (live & (d != tp.steps[jnp.minimum(kn, kmax - 1)]))
    i_dec = jnp.clip(kn - 1, 0, kmax - 2)
    i_exe = jnp.minimum(kn, kmax - 1)
    sel = lambda new, old: jnp.where(at, new, old)  # noqa: E731
    return _Robot(
        k=sel(kn, robot.k), step=sel(new_step, robot.step), pose=sel(start, robot.pose), belief=sel(belief, robot.belief),
        alt=sel(alt, robot.alt), halted=sel(halted, robot.halted), next_step=jnp.where(new_step >= 0, new_step, _STAND),
        next_pose=start, stream=robot.stream,
        decisions=robot.decisions.at[i_dec].set(sel(dec, robot.decisions[i_dec])),
        executed=robot.executed.at[i_exe].set(sel(jnp.maximum(new_step, -1), robot.executed[i_exe])),
        detected=robot.detected,
    )


def _detect(tp, robot: _Robot, sample, b, t_end) -> _Robot:
    """Recover mode, after sample ``b``: while executing a decided step of the dance, an
    interaction force above :data:`DETECT_FORCE_N` means the step is wrong: the robot switches
    to its second guess in phase (the same start pose, the same phase: both candidates leave
    from the end of the previous step) and believes it; once per step."""
    nxt = tp.start_times[jnp.minimum(robot.k + 1, tp.n_steps)]
    armed = (t_end >= tp.start_times[robot.k] + DETECT_ARM_S) & (t_end < nxt - DETECT_DISARM_S)
    i = jnp.clip(robot.k - 1, 0, robot.detected.shape[0] - 1)
    fire = ((robot.step >= 0) & (robot.k >= 1) & armed & (robot.detected[i] < 0)
            & (jnp.hypot(sample[0], sample[1]) > DETECT_FORCE_N))
    return robot._replace(
        step=jnp.where(fire, robot.alt, robot.step), belief=jnp.where(fire, robot.alt, robot.belief),
        detected=robot.detected.at[i].set(jnp.where(fire, b, robot.detected[i])),
    )


def _rollout_one_closed(
    m, tp: human.TrialParams, noise_key: PRNGKeyArray, core: online.OnlineCore, loop: ClosedLoop, *, n_blocks: int,
    decimate: int, geom: Geometry, on_error: str,
) -> ClosedOut:
    """One world in closed loop, in MJX: the robot's reference follows its own decisions.

    The same physics step as :func:`_rollout_one` (the leader's hands from his true plan, the
    coupling, the Motion Generator, ``_mjx_step``), with the reference from the robot's plan
    (:func:`_robot_reference`) instead of the leader's. Each recorded sample (the block's mean
    plus its sensor noise, the same draw as open loop's, made up front) is pushed into the
    estimator's stream; boundaries and decisions happen between samples
    (:func:`_at_boundary`), recover mode's detection after each (:func:`_detect`).
    """
    mjx = load_mjx()

    recover = on_error == "recover"
    upper = ids()["upper"]
    dt = m.opt.timestep
    kmax = tp.steps.shape[0]
    d = _mjx_init(m, _start_pose(tp))
    with jax.numpy_rank_promotion("allow"):
        blank = mjx.make_data(m)
    noise = jax.random.normal(noise_key, (n_blocks, 6), jnp.float32) * tp.sensor_noise / jnp.sqrt(float(decimate))
    first = tp.steps[0]
    robot = _Robot(
        k=jnp.zeros((), jnp.int32), step=first, pose=tp.start_poses[0], belief=first, alt=first,
        halted=jnp.zeros((), bool), next_step=first, next_pose=tp.start_poses[0], stream=core.init_stream(6),
        decisions=jnp.full((kmax - 1,), _NOT_REACHED, jnp.int32),
        executed=jnp.full((kmax,), -1, jnp.int32).at[0].set(first),
        detected=jnp.full((kmax - 1,), -1, jnp.int32),
    )

    def phys(robot, carry, i):
        s, filt = carry
        t = i.astype(jnp.float32) * dt
        with jax.named_scope("leader"):
            hp, hv = human.hand_target(geom, tp, t)
        with jax.named_scope("robot_plan"):
            rp, rv = jax.jvp(lambda tt: _robot_reference(tp, robot, tt), (t,), (jnp.ones_like(t),))
            yielding = robot.step == _YIELD
            rp = jnp.where(yielding, s.qpos[:3], rp)
            rv = jnp.where(yielding, jnp.zeros_like(rv), rv)
        with jax.named_scope("controller"):
            filt = controller.filter_sensor(filt, s.sensordata[:6], dt)
            wrench, ctrl = _control(jnp, geom, hp, hv, rp, rv, s.qpos, s.qvel, filt, tp.stiffness, tp.damping)
        d = _mjx_step(m, blank.replace(qpos=s.qpos, qvel=s.qvel, act=s.act, ctrl=ctrl,
                                       xfrc_applied=blank.xfrc_applied.at[upper].set(wrench)))
        return (_PhysState(d.qpos, d.qvel, d.act, d.sensordata), filt), (d.sensordata[:6], jnp.hypot(wrench[0], wrench[1]))

    def block(carry, xs):
        b, noise_b = xs
        s, filt, robot = carry
        with jax.named_scope("estimator"):
            # Only at a boundary's sample or the one before (the provisional decision): a
            # while loop of 0 or 1 iterations, so that under vmap the decision runs only in
            # blocks where some world of the batch needs it (a batched cond would run it every
            # block for all; measured 0.71x open loop's steps/s that way, 64 worlds).
            kn = jnp.minimum(robot.k + 1, kmax)
            need = (robot.k + 1 < tp.n_steps) & ((b == loop.bounds[kn]) | (b + 1 == loop.bounds[kn]))
            robot, _ = lax.while_loop(
                lambda c: c[1],
                lambda c: (_at_boundary(core, tp, loop, c[0], b, s.qpos[:3], recover), jnp.zeros((), bool)),
                (robot, need))
        (s, filt), (sens, fxy) = lax.scan(partial(phys, robot), (s, filt), b * decimate + jnp.arange(decimate))
        sample = jnp.mean(sens, axis=0) + noise_b
        robot = robot._replace(stream=online.push(core.spec, robot.stream, sample))
        if recover:
            robot = _detect(tp, robot, sample, b, (b + 1).astype(jnp.float32) * (decimate * dt))
        return (s, filt, robot), (sample, jnp.max(fxy))

    state = _PhysState(d.qpos, d.qvel, d.act, d.sensordata)
    (_, _, robot), (out, fxy) = lax.scan(block, (state, d.sensordata[:6], robot), (jnp.arange(n_blocks), noise))
    return ClosedOut(out, fxy, robot.decisions, robot.executed, robot.detected)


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
    one = partial(_rollout_one, n_blocks=n_blocks, decimate=decimate, geom=geom)
    run = _shard_worlds(lambda m, world: one(m, *world), local_batch)
    return lambda m, tps, keys: run(m, (tps, keys))


def _shard_worlds(one, local_batch: int):
    """``run(rep, world)``: ``one(rep, world_i)`` for every world, ``shard_map`` over every
    device, :data:`LOCAL_BATCH` worlds vmapped at a time inside each (``lax.map``); ``rep``
    is replicated (the model, an estimator), ``world`` a pytree with ``W`` leading."""
    from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

    mesh = Mesh(np.array(jax.devices()), ("w",))

    def local(rep, world):
        return lax.map(lambda a: one(rep, a), world, batch_size=local_batch)

    fn = jax.jit(jax.shard_map(local, mesh=mesh, in_specs=(P(), P("w")), out_specs=P("w"), check_vma=False),
                 compiler_options=_compiler_options())
    rep_s, part = NamedSharding(mesh, P()), NamedSharding(mesh, P("w"))
    if jax.process_count() == 1:
        return lambda rep, world: fn(jax.device_put(rep, rep_s), jax.device_put(world, part))
    from jax.experimental import multihost_utils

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


@functools.lru_cache(maxsize=None)
def _process_mjx_model():
    """:func:`sim.model.mjx_model` on this process's first device (``mjx.put_model`` puts it on
    ``jax.devices()[0]``: under ``jax.distributed``, process 0's device, which the others cannot
    read)."""
    mjx = load_mjx()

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


def _closed_batch_impl(m, core, tps, keys, loop, n_blocks, decimate, geom, on_error):
    one = partial(_rollout_one_closed, n_blocks=n_blocks, decimate=decimate, geom=geom, on_error=on_error)
    return jax.vmap(one, in_axes=(None, 0, 0, None, 0))(m, tps, keys, core, loop)


@functools.lru_cache(maxsize=None)
def _closed_batch_runner():
    return jax.jit(_closed_batch_impl, static_argnames=("n_blocks", "decimate", "geom", "on_error"),
                   compiler_options=_compiler_options())


def run_closed_worlds(tps: human.TrialParams, keys: WorldKeys, n_blocks: int, decimate: int,
                      core: online.OnlineCore, loop: ClosedLoop, on_error: str = "halt") -> ClosedOut:
    """A batch of worlds in closed loop: the robot dances on its own online estimates.

    Args:
        tps, keys, n_blocks, decimate: as for :func:`run_worlds`.
        core: the estimator's online core (``est.online_core(rate_hz)`` at the recording
            rate), carried into the scan (one copy for all worlds; kappa and L are data).
        loop: per world, its boundaries in recorded samples and its subject.
        on_error: ``"halt"`` or ``"recover"`` (see :func:`simulate`).

    Devices as for :func:`run_worlds` (``shard_map`` over all of them, or one ``jit(vmap)``).

    What the robot does, per world (the carry holds its plan: the step it executes, that
    step's start pose, the leader's step period it is in, and the online stream):

    * every recorded sample (the mean of ``decimate`` physics steps plus its sensor noise,
      exactly the Dataset's sample) is pushed into the stream;
    * at boundary ``k`` (``0 < k < n``; the sample ``bounds[k]`` is about to start, so the
      stream holds samples ``0 .. bounds[k] - 1``, the offline window of that transition) it
      decides with ``prev`` = the step it believes it just danced, and executes the decided
      step from the end pose of its own previous step: its reference is
      ``follower_pose(compose(start_pose, step_pose(step, phase)))``, phase over the
      leader's nominal period ``start_times[k] .. start_times[k + 1]``. Between
      ``start_times[k]`` and the decision (at most half a sample when the rounded boundary
      falls after it) the reference stays at the previous step's end pose;
    * STOP: it stands, the reference frozen at its previous step's end pose (min-jerk steps end
      at rest, so it decelerates smoothly); a mistake: it executes the wrong step while the
      leader leads his own, so the coupling force rises.

    Halt (the paper's protocol): the first STOP or mistake ends the dance; the robot stands at
    every later boundary and those transitions are recorded as never reached (-2).

    Recover (beyond the paper): a wrong step is detected from the interaction force the robot
    measures, ``|F_xy|`` of its recorded F/T sample above :data:`DETECT_FORCE_N` while it
    executes a decided step, from :data:`DETECT_ARM_S` after the boundary (the lead itself is
    released by then) until :data:`DETECT_DISARM_S` before the next one (where the next lead
    builds up: with the leads of issue 13, 80-150 N of |F_xy| at a boundary, a detector armed
    to the end of the step fired on every correct one). Measured (keys 0 and 1, subjects A,
    B, C, 5 trials each of both paper sequences, open loop, i.e. always the correct step): in
    that window the largest ``|F_xy|`` sample of a step is 30-50 N for A and B (median 33 N)
    and at most 108 N for C (median 38 N); after a wrong step (an estimator with its models
    permuted among each step's candidates) it passes 150 N 0.75-0.9 s into the step and
    reaches ~220 N in the window. 150 N leaves margin above every correct step seen. (The
    running likelihood of its own step's model was the other candidate; the HMMs only model
    the last ``t_effective`` before a boundary, not a whole step, so they say nothing
    mid-step.) On detection it *switches* to its second guess (the runner-up candidate at that
    boundary), in phase: both candidates leave from the end of its previous step, so its
    reference becomes that step's trajectory from the same start pose at the same phase, and
    its tracking pulls it over (the follow-up paper's error recovery: detect the mistake early
    and switch to the step the human actually leads); it believes that step and decides the
    next boundary from it. One detection per step. (Until issue 13 it yielded instead,
    reference = its measured pose, pure admittance, and rejoined at the next boundary; with the
    stiffer Motion Generator the window before that boundary, recorded while it yielded, was
    unlike any training window and every later decision failed.) After a STOP it stands and
    yields; at the next boundary it *rejoins*: its start pose is resynchronised to its measured
    pose (as a leader pose, through the inverse hold), it decides the next step with ``prev`` =
    its best candidate, and executes it. The robot never reads the leader's plan:
    only its F/T stream, its measured pose, the Knowledge and the music's timing.
    """
    if on_error not in ON_ERROR:
        raise ValueError(f"on_error must be 'halt' or 'recover', got {on_error!r}")
    m, geom = (mjx_model() if jax.process_count() == 1 else _process_mjx_model()), geometry()
    n_dev = jax.device_count()
    w = jax.tree.leaves(tps)[0].shape[0]
    if n_dev > 1 and w % n_dev == 0:
        key = ("closed", n_blocks, decimate, n_dev, geom, LOCAL_BATCH, on_error)
        if key not in _RUNNERS:
            one = partial(_rollout_one_closed, n_blocks=n_blocks, decimate=decimate, geom=geom, on_error=on_error)
            _RUNNERS[key] = _shard_worlds(lambda rep, world: one(rep[0], world[0], world[1], rep[1], world[2]),
                                          LOCAL_BATCH)
        return _RUNNERS[key]((m, core), (tps, keys, loop))
    return _closed_batch_runner()(m, core, tps, keys, loop, n_blocks=n_blocks, decimate=decimate, geom=geom,
                                  on_error=on_error)


def _rollout_native(
    tp: human.TrialParams, noise_key: PRNGKeyArray, *, n_blocks: int, decimate: int, qvel_out: np.ndarray | None = None
) -> Float[np.ndarray, "F D"]:
    """The same rollout on plain MuJoCo (float64), one ``mj_step`` at a time; ``qvel_out``
    (``[n_blocks * decimate, 3]``, optional) receives the base's velocity after every step."""
    import mujoco

    model, geom = mj_model(), geometry()
    data = mujoco.MjData(model)
    upper = ids(model)["upper"]
    n = n_blocks * decimate
    ts = jnp.arange(n, dtype=jnp.float32) * model.opt.timestep
    hp, hv, rp, rv = (np.asarray(a, np.float64) for a in _targets_over_time(geom, tp, ts))
    data.qpos[:3] = np.asarray(_start_pose(tp), np.float64)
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
        if qvel_out is not None:
            qvel_out[i] = data.qvel[:3]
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
    check_key("key", key)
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
             decimate: int = 10, chunk_size: int = 256, progress: bool | None = None, estimator=None,
             on_error: str = "halt") -> Dataset:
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
        estimator: None (open loop: the robot always executes the leader's next step; the
            recorder as it always was, bit for bit), or a fitted method with
            ``.online_core(rate_hz)`` (``StepEstimator``, ``NeuralNetwork``) or an
            ``online.OnlineCore`` at the recording rate: closed loop, the robot executes its
            own online decisions (:func:`run_closed_worlds`; MJX only). A per-subject
            estimator's subject ids must be this simulation's subject indices.
        on_error: closed loop: ``"halt"`` (the paper's protocol: the dance ends at the first
            STOP or mistake) or ``"recover"`` (the robot detects a wrong step from the
            interaction force and switches to its second guess in phase; after a STOP it
            rejoins at the next boundary).

    Returns:
        A :class:`danceestim.data.Dataset`, one rollout per world in :func:`plan_worlds`' order.
        Closed loop adds ``decisions``, ``executed``, ``peak_force`` and ``detected``. Every
        dance starts with a lead-in measure (:func:`sim.human.lead_in_step` of its first step;
        ``meta["lead_in"]``) recorded before ``boundaries[0]``, not among its ``steps``: its
        transitions (``Dataset.transitions()``) start at ``steps[0] -> steps[1]``, entered
        from steady dancing. The robot knows the lead-in and the first step (closed loop too).

    Counting closed-loop outcomes: in halt mode transitions after the first error are never
    reached (-2). Method 1 (per-transition success rate) should count only reached
    transitions in its denominator and report the never-reached ones separately; method 2
    (whole dances) counts a dance with any STOP or mistake as failed.
    :func:`closed_loop_summary` counts both, and recover mode's detections.
    """
    decimate, chunk_size = _check_options(backend, decimate, chunk_size)
    if estimator is not None and backend != "mjx":
        raise ValueError("the closed loop (estimator=) runs in MJX only: use backend='mjx'")
    if on_error not in ON_ERROR:
        raise ValueError(f"on_error must be 'halt' or 'recover', got {on_error!r}")
    plan = plan_worlds(subjects, sequences, n_trials, key=key)
    rate = 1.0 / (float(mj_model().opt.timestep) * decimate)
    n_blocks = _recorded_length(plan, rate)
    if estimator is None:
        forces = _run_chunks(plan, n_blocks, decimate, backend=backend, chunk_size=chunk_size, progress=progress)
        return _dataset(plan, forces, rate, key=key, backend=backend, decimate=decimate)
    core = _online_core(estimator, rate, plan)
    out = _run_chunks(plan, n_blocks, decimate, backend=backend, chunk_size=chunk_size, progress=progress,
                      closed=(core, on_error, _boundary_samples(plan, rate)))
    return _dataset(plan, out.forces, rate, key=key, backend=backend, decimate=decimate,
                    closed=(out, core.kind, on_error))


def _online_core(estimator, rate: float, plan: WorldPlan) -> online.OnlineCore:
    """The estimator's online core at the recording rate, checked against the plan."""
    if isinstance(estimator, online.OnlineCore):
        core = estimator
    elif hasattr(estimator, "online_core"):
        core = estimator.online_core(rate)
    else:
        raise TypeError(f"estimator must have an online_core(rate_hz) method (StepEstimator, NeuralNetwork) or be "
                        f"an online.OnlineCore, got {type(estimator).__name__}")
    if not isinstance(core, online.OnlineCore):
        raise TypeError(f"estimator.online_core() must return an online.OnlineCore, got {type(core).__name__}")
    if abs(core.spec.rate_hz - rate) > 1e-9 * rate:
        raise ValueError(f"the estimator's stream runs at {core.spec.rate_hz:g} Hz, the recording at {rate:g} Hz")
    if core.subjects is not None:
        fitted = set(np.asarray(core.subjects).tolist())
        missing = sorted(set(plan.subject.tolist()) - fitted)
        if missing:
            raise ValueError(f"the per-subject estimator has no models for subject(s) {missing} of this simulation "
                             f"(fitted: {sorted(fitted)})")
    return core


def _boundary_samples(plan: WorldPlan, rate: float) -> np.ndarray:
    """Every world's boundaries in recorded samples, as the Dataset has them."""
    return np.round(np.asarray(plan.trials.start_times) * rate).astype(np.int32)  # float32 * rate, as _dataset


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
                progress: bool | None, closed=None):
    """Every world's F/T: ``chunk_size`` worlds per compiled MJX call (padded to one width, so
    one compile), or one native rollout at a time; a progress bar over the chunks. With
    ``closed = (core, on_error, bounds)``: every world's :class:`ClosedOut` (host arrays)."""
    from tqdm.auto import tqdm

    r = plan.subject.shape[0]
    forces = np.zeros((r, n_blocks, 6), np.float32)
    outs = []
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
                if closed is None:
                    forces[idx] = np.asarray(run_worlds(batch, plan.noise_keys[pad], n_blocks, decimate))[: len(idx)]
                else:
                    core, on_error, bounds = closed
                    loop = ClosedLoop(jnp.asarray(bounds[pad]), jnp.asarray(plan.subject[pad].astype(np.int32)))
                    got = run_closed_worlds(batch, plan.noise_keys[pad], n_blocks, decimate, core, loop, on_error)
                    outs.append(jax.tree.map(lambda x: np.asarray(x)[: len(idx)], got))
            else:
                w = idx[0]
                tp = jax.tree.map(lambda x: x[w], plan.trials)
                forces[w] = _rollout_native(tp, plan.noise_keys[w], n_blocks=n_blocks, decimate=decimate)
            bar.update(len(idx))
    if closed is not None:
        return ClosedOut(*(np.concatenate(x) for x in zip(*outs)))
    return forces


def _key_words(key: PRNGKeyArray) -> list[int]:
    """The key's raw words (typed keys unwrapped), for the dataset's metadata."""
    raw = jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else key
    return np.asarray(raw).ravel().tolist()


def _dataset(plan: WorldPlan, forces: Float[np.ndarray, "W F D"], rate: float, *, key: PRNGKeyArray, backend: str,
             decimate: int, closed=None) -> Dataset:
    """The recorded dances with their labels: steps, boundaries (in samples) and lengths; with
    ``closed = (ClosedOut, method kind, on_error)`` the closed loop's fields too."""
    n_blocks = forces.shape[1]
    seqs = plan.sequences
    n = np.asarray(plan.trials.n_steps).astype(np.int64)[:, None]
    k = np.arange(plan.trials.steps.shape[1])
    steps = np.where(k < n, np.asarray(plan.trials.steps), -1).astype(np.int32)
    on_time = np.round(np.asarray(plan.trials.start_times) * rate).astype(np.int32)  # float32 * rate, as per world
    bounds = np.where(np.arange(on_time.shape[1]) <= n, on_time, -1).astype(np.int32)
    n_samples = np.minimum(n_blocks, np.take_along_axis(bounds, n, 1)[:, 0] + round(TAIL_S * rate)).astype(np.int32)
    key_data = _key_words(key)
    meta = {"backend": backend, "decimate": decimate, "sequence": plan.sequence.tolist(),
            "sequences": [list(s) for s in seqs], "key": key_data, "sim_version": SIM_VERSION,
            "lead_in": {"measures": human.LEAD_IN_MEASURES, "steps": [int(human.lead_in_step(s[0])) for s in seqs]},
            "subjects": {s.name: {f: getattr(s, f) for f in human._FIELDS} for s in plan.subjects}}
    extra = {}
    if closed is not None:
        out, kind, on_error = closed
        meta["closed_loop"] = {"method": kind, "on_error": on_error, "detect_force_n": DETECT_FORCE_N,
                               "detect_window_s": [DETECT_ARM_S, DETECT_DISARM_S]}
        extra = dict(decisions=out.decisions.astype(np.int32), executed=out.executed.astype(np.int32),
                     peak_force=_peak_force(out.force_xy, bounds, n[:, 0], out.decisions),
                     detected=out.detected.astype(np.int32))
    return Dataset(
        forces=forces, n_samples=n_samples, steps=steps, boundaries=bounds,
        subject=plan.subject.astype(np.int32), trial=plan.trial.astype(np.int32),
        rate_hz=rate, subject_names=tuple(s.name for s in plan.subjects), seed=int(key_data[-1]),
        meta=meta, **extra,
    )


def _peak_force(force_xy, bounds, n, decisions) -> np.ndarray:
    """Per transition ``k`` (into step ``k + 1``): the peak coupling ``|F_xy|`` over that step's
    samples ``bounds[k + 1] .. bounds[k + 2]``; NaN where never reached or padding."""
    r, k1 = decisions.shape
    peak = np.full((r, k1), np.nan, np.float32)
    for w in range(r):
        for k in range(int(n[w]) - 1):
            if decisions[w, k] != _NOT_REACHED:
                peak[w, k] = force_xy[w, bounds[w, k + 1]: bounds[w, k + 2]].max()
    return peak


def closed_loop_summary(ds: Dataset) -> dict:
    """Counts of a closed-loop dataset (what ``experiments`` tables report).

    Returns a dict: ``reached`` / ``never_reached`` transitions; ``success``, ``stop``,
    ``mistake`` counts among the reached ones (method 1's denominator is ``reached``);
    ``dances``, ``completed`` (halt: every transition a success, i.e. method 2's successes;
    recover: the robot dances the leader's last step, undetected); ``detected`` (recover:
    steps found wrong), ``false_alarms`` (of those, steps that were right), ``detect_delay_s`` (per detection: seconds after the boundary),
    ``peak_force_correct`` / ``peak_force_error`` (N: medians of the per-step peak after
    correct and after wrong decisions, STOP included).
    """
    if ds.decisions is None:
        raise ValueError("not a closed-loop dataset (simulate(..., estimator=...) makes one)")
    counts = summarize_closed_loop(ds.decisions, ds.transitions())  # Tables I/II's counting, one place
    truth = ds.steps[:, 1:]
    reached = (truth >= 0) & (ds.decisions != _NOT_REACHED)
    ok = reached & (ds.decisions == truth)
    n = (ds.steps >= 0).sum(1)
    if ds.meta.get("closed_loop", {}).get("on_error") == "recover":
        last = ds.executed[np.arange(ds.n_rollouts), n - 1] == ds.steps[np.arange(ds.n_rollouts), n - 1]
        completed = int((last & (ds.detected[np.arange(ds.n_rollouts), n - 2] < 0)).sum())
    else:
        completed = counts["completed_sequences"]
    det = ds.detected >= 0
    delay = (ds.detected - ds.boundaries[:, 1:-1])[det] / ds.rate_hz
    false_alarms = det & (ds.executed[:, 1:] == truth)
    med = lambda x: float(np.median(x)) if x.size else float("nan")  # noqa: E731
    return dict(reached=counts["transitions"] - counts["not_reached"], never_reached=counts["not_reached"],
                success=counts["success"], stop=counts["stop"], mistake=counts["mistake"], dances=ds.n_rollouts,
                completed=completed, detected=int(det.sum()), false_alarms=int(false_alarms.sum()),
                detect_delay_s=delay.tolist(), peak_force_correct=med(ds.peak_force[ok]),
                peak_force_error=med(ds.peak_force[reached & ~ok]))
