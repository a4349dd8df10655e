"""The closed loop: the robot decides online, inside the rollout, and dances its own decisions.

The same physics as :mod:`sim.physics` (the leader's hands from his true plan, the coupling,
the Motion Generator, :func:`sim.physics.mjx_step`), with the robot's reference from its own
plan instead of the leader's. The robot's plan is carried through the scan: each recorded
sample is pushed into its estimator's online stream (:mod:`danceestim.online`); at each of the
leader's step boundaries (timed by the music) it decides the next step and executes it; on an
error it halts (the paper's protocol) or, in recover mode, detects a wrong step from the
interaction force and switches to its second guess. :func:`run_closed_worlds` runs a batch
(:func:`closed_batch_runner` on one device, or ``shard_map`` over devices, :mod:`sim.parallel`);
:func:`sim.simulate` with ``estimator=`` is its entry point.

Imports: JAX, NumPy, ``danceestim`` (the Knowledge, the online core) and :mod:`sim.controller`,
:mod:`sim.human`, :mod:`sim.model`, :mod:`sim.parallel`, :mod:`sim.physics`.
"""

from __future__ import annotations

import functools
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, PRNGKeyArray

from danceestim import online
from danceestim.knowledge import HOLD_DISTANCE, Decision, candidate_table, compose, follower_pose, step_pose
from danceestim.sim import controller, human
from danceestim.sim._shapes import WorldKeys
from danceestim.sim.model import Geometry, geometry, ids
from danceestim.sim.model import mjx as load_mjx
from danceestim.sim.parallel import LOCAL_BATCH, compiler_options, device_model, shard_worlds, splits
from danceestim.sim.physics import PhysState, control, mjx_init, mjx_step, start_pose

__all__ = [
    "DETECT_ARM_S",
    "DETECT_DISARM_S",
    "DETECT_FORCE_N",
    "ON_ERROR",
    "ClosedLoop",
    "ClosedOut",
    "closed_batch_runner",
    "run_closed_worlds",
]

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
            Dataset's ``boundaries``: ``round(start_times * rate)``,
            :func:`sim.plan.boundary_samples`). The robot times its boundaries by the music
            (the nominal ``start_times``) and decides at the first sample it can: when sample
            ``bounds[k] - 1`` is recorded.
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


# ----------------------------------------------------------------------------- closed loop, one world


def _robot_reference(tp: human.TrialParams, robot: _Robot, t):
    """The robot's reference pose at ``t``: the follower pose of its own plan, ``compose(start
    pose, step_pose(executed step, phase))``, phase by the leader's nominal step period (the
    same arithmetic as ``human.leader_pose``, so a correct plan gives the open loop's
    reference).

    Past the nominal start of the next step but before its decision (when the rounded
    boundary sample falls after ``start_times[k + 1]``: at most half a sample) it runs the
    provisional next step, decided one sample earlier (almost always the same decision; a
    standstill there would put ~1e-2 N of velocity step into the consistency with open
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
        k=sel(kn, robot.k), step=sel(new_step, robot.step), pose=sel(start, robot.pose),
        belief=sel(belief, robot.belief), alt=sel(alt, robot.alt), halted=sel(halted, robot.halted),
        next_step=jnp.where(new_step >= 0, new_step, _STAND), next_pose=start, stream=robot.stream,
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

    The same physics step as the open loop (the leader's hands from his true plan, the
    coupling, the Motion Generator, :func:`sim.physics.mjx_step`), with the reference from the
    robot's plan (:func:`_robot_reference`) instead of the leader's. Each recorded sample (the
    block's mean plus its sensor noise, the same draw as open loop's, made up front) is pushed
    into the estimator's stream; boundaries and decisions happen between samples
    (:func:`_at_boundary`), recover mode's detection after each (:func:`_detect`).
    """
    mjx = load_mjx()

    recover = on_error == "recover"
    upper = ids()["upper"]
    dt = m.opt.timestep
    kmax = tp.steps.shape[0]
    d = mjx_init(m, start_pose(tp))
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
            wrench, ctrl = control(jnp, geom, hp, hv, rp, rv, s.qpos, s.qvel, filt, tp.stiffness, tp.damping)
        d = mjx_step(m, blank.replace(qpos=s.qpos, qvel=s.qvel, act=s.act, ctrl=ctrl,
                                      xfrc_applied=blank.xfrc_applied.at[upper].set(wrench)))
        state = PhysState(d.qpos, d.qvel, d.act, d.sensordata)
        return (state, filt), (d.sensordata[:6], jnp.hypot(wrench[0], wrench[1]))

    def block(carry, xs):
        b, noise_b = xs
        s, filt, robot = carry
        with jax.named_scope("estimator"):
            # Only at a boundary's sample or the one before (the provisional decision): a
            # while loop of 0 or 1 iterations, so that under vmap the decision runs only in
            # blocks where some world of the batch needs it (a batched cond would run it every
            # block for every world).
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

    state = PhysState(d.qpos, d.qvel, d.act, d.sensordata)
    (_, _, robot), (out, fxy) = lax.scan(block, (state, d.sensordata[:6], robot), (jnp.arange(n_blocks), noise))
    return ClosedOut(out, fxy, robot.decisions, robot.executed, robot.detected)


# ----------------------------------------------------------------------------- batches of worlds


def _closed_batch_impl(m, core, tps, keys, loop, n_blocks, decimate, geom, on_error):
    one = partial(_rollout_one_closed, n_blocks=n_blocks, decimate=decimate, geom=geom, on_error=on_error)
    return jax.vmap(one, in_axes=(None, 0, 0, None, 0))(m, tps, keys, core, loop)


@functools.cache
def closed_batch_runner():
    """The closed loop on one device: ``jit(vmap)`` over worlds, compiled with
    :func:`sim.parallel.compiler_options`, called as ``runner(m, core, tps, keys, loop,
    n_blocks=..., decimate=..., geom=..., on_error=...)`` (``m``: the MJX model, passed as
    data; ``core`` shared by all worlds; the rest as for :func:`run_closed_worlds`; ``geom``:
    the model's geometry, static). :func:`run_closed_worlds` calls it where the batch is not
    split over devices."""
    return jax.jit(_closed_batch_impl, static_argnames=("n_blocks", "decimate", "geom", "on_error"),
                   compiler_options=compiler_options())


_RUNNERS: dict = {}


def run_closed_worlds(tps: human.TrialParams, keys: WorldKeys, n_blocks: int, decimate: int,
                      core: online.OnlineCore, loop: ClosedLoop, on_error: str = "halt") -> ClosedOut:
    """A batch of worlds in closed loop: the robot dances on its own online estimates.

    Args:
        tps, keys, n_blocks, decimate: as for :func:`sim.physics.run_worlds`.
        core: the estimator's online core (``est.online_core(rate_hz)`` at the recording
            rate), carried into the scan (one copy for all worlds; kappa and L are data).
        loop: per world, its boundaries in recorded samples and its subject.
        on_error: ``"halt"`` or ``"recover"`` (see :func:`sim.simulate`).

    Devices as for :func:`sim.physics.run_worlds` (``shard_map`` over all of them, or one
    ``jit(vmap)``, :func:`closed_batch_runner`).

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
    builds up: with these leads, 80-150 N of |F_xy| at a boundary, a detector armed to the end
    of the step fires on every correct one). Measured (keys 0 and 1, subjects A, B, C, 5
    trials each of both paper sequences, open loop, i.e. always the correct step): in that
    window the largest ``|F_xy|`` sample of a step is 30-50 N for A and B (median 33 N) and at
    most 108 N for C (median 38 N); after a wrong step (an estimator with its models permuted
    among each step's candidates) it passes 150 N 0.75-0.9 s into the step and reaches ~220 N
    in the window. 150 N leaves margin above every correct step seen. (The running likelihood
    of its own step's model is no alternative: the HMMs only model the last ``t_effective``
    before a boundary, not a whole step, so they say nothing mid-step.) On detection it
    *switches* to its second guess (the runner-up candidate at that boundary), in phase: both
    candidates leave from the end of its previous step, so its reference becomes that step's
    trajectory from the same start pose at the same phase, and its tracking pulls it over (the
    follow-up paper's error recovery: detect the mistake early and switch to the step the human
    actually leads); it believes that step and decides the next boundary from it. One
    detection per step. (Yielding instead, reference = its measured pose, pure admittance,
    until the next boundary, fails with this stiff Motion Generator: the window before that
    boundary, recorded while it yields, is unlike any training window and every later decision
    fails.) After a STOP it stands and yields; at the next boundary it *rejoins*: its start
    pose is resynchronised to its measured pose (as a leader pose, through the inverse hold),
    it decides the next step with ``prev`` = its best candidate, and executes it. The robot
    never reads the leader's plan: only its F/T stream, its measured pose, the Knowledge and
    the music's timing.
    """
    if on_error not in ON_ERROR:
        raise ValueError(f"on_error must be 'halt' or 'recover', got {on_error!r}")
    m, geom = device_model(), geometry()
    w = jax.tree.leaves(tps)[0].shape[0]
    if splits(w):
        key = (n_blocks, decimate, jax.device_count(), geom, LOCAL_BATCH, on_error)
        if key not in _RUNNERS:
            one = partial(_rollout_one_closed, n_blocks=n_blocks, decimate=decimate, geom=geom, on_error=on_error)
            _RUNNERS[key] = shard_worlds(lambda rep, world: one(rep[0], world[0], world[1], rep[1], world[2]),
                                         LOCAL_BATCH)
        return _RUNNERS[key]((m, core), (tps, keys, loop))
    return closed_batch_runner()(m, core, tps, keys, loop, n_blocks=n_blocks, decimate=decimate, geom=geom,
                                 on_error=on_error)
