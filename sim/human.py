"""Synthetic human leaders: subjects, their trial-to-trial variation, and their hand motion.

A leader holds the robot's upper body in dance frame; his hands are a spring-damper (see
``controller.coupling_wrench``) whose rest pose is where the follower should be, taken from the
Knowledge trajectories, *plus the lead*: some ``lead_time`` before each step boundary the
leader starts pushing (and, for turns, twisting) towards the next step. The push is
``lead_gain`` newtons in the direction the next step starts moving, blended with a generic
forward push by ``1 - distinctness`` (a vague lead), rotated by a per-trial direction error,
scaled by a per-trial amplitude factor and shifted by a per-trial timing jitter. The whole
hand trajectory also runs ``lag`` seconds ahead of (or behind) the music, drawn per trial.

Parameter choices (physical reasoning, not tuned to any estimation method):

* arm stiffness 1500 N/m and damping 120 N s/m: measured human arm endpoint stiffness in
  relaxed posture is a few hundred to ~2000 N/m;
* lead forces 10-40 N: ballroom leads are gentle; the paper's novice Fy at CCR transitions was
  30-60 N *including* the robot's inertia, which this model adds through the physics;
* experienced leaders (A, B) start leading ~0.3 s (about half a beat at 90 bpm) before the
  boundary, with 10-15 % amplitude and 0.1-0.15 rad direction variation and 20-30 ms jitter;
  the novice C leads later and weaker, with 40 % amplitude and 0.5 rad direction variation,
  100 ms jitter and a less distinct lead (distinctness 0.5), so his instantaneous force at
  the boundary overlaps between transitions while the time course over the window differs;
* tempo 90 bpm (a slow waltz, 2 s a measure), trial std 1-4 bpm; sensor noise 0.5-1 N.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int, PRNGKeyArray

from danceestim.knowledge import (
    BEATS_PER_MEASURE,
    STEP_GEOMETRY,
    Step,
    compose,
    follower_pose,
    sequence_start_poses,
    step_pose,
)
from danceestim.shapes import ArrayLike
from danceestim.validation import check_int
from danceestim.sim._shapes import Scalar
from danceestim.sim.model import Geometry

__all__ = [
    "Subject", "SUBJECTS", "sample_subjects", "TrialParams", "TrialNormals", "trial_normals",
    "trials_from_normals", "draw_trial",
    "leader_pose", "reference_pose", "lead_wrench", "hand_target",
]


@dataclasses.dataclass(frozen=True)
class Subject:
    """Parameters of a synthetic leader (units: s, N, rad, bpm)."""

    name: str
    lead_time: float = 0.30
    lead_gain: float = 30.0
    twist_gain: float = 6.0  # N m of yaw lead for turning steps
    distinctness: float = 1.0
    amp_std: float = 0.10
    dir_std: float = 0.10
    jitter_std: float = 0.02
    lag_mean: float = 0.0
    lag_std: float = 0.02
    tempo_bpm: float = 90.0
    tempo_std: float = 1.0
    sensor_noise: float = 0.5
    stiffness: float = 1500.0
    damping: float = 120.0

    def check(self) -> "Subject":
        for f in dataclasses.fields(self):
            if f.name == "name":
                continue
            v = getattr(self, f.name)
            if not np.isfinite(v):
                raise ValueError(f"subject {self.name}: {f.name} is not finite ({v})")
            if f.name != "lag_mean" and v < 0:
                raise ValueError(f"subject {self.name}: {f.name} must be >= 0, got {v}")
        if not 0 <= self.distinctness <= 1:
            raise ValueError(f"subject {self.name}: distinctness must lie in [0, 1]")
        if self.lead_time <= 0 or self.tempo_bpm <= 0 or self.stiffness <= 0:
            raise ValueError(f"subject {self.name}: lead_time, tempo_bpm and stiffness must be positive")
        return self


_FIELDS = [f.name for f in dataclasses.fields(Subject) if f.name != "name"]

SUBJECTS: dict[str, Subject] = {
    "A": Subject("A", lead_time=0.32, lead_gain=32.0, twist_gain=7.0, distinctness=1.0, amp_std=0.10,
                 dir_std=0.10, jitter_std=0.02, lag_std=0.02, tempo_std=1.0, sensor_noise=0.5),
    "B": Subject("B", lead_time=0.28, lead_gain=28.0, twist_gain=6.0, distinctness=0.9, amp_std=0.15,
                 dir_std=0.15, jitter_std=0.03, lag_std=0.03, tempo_std=2.0, sensor_noise=0.5),
    "C": Subject("C", lead_time=0.22, lead_gain=18.0, twist_gain=4.0, distinctness=0.5, amp_std=0.40,
                 dir_std=0.50, jitter_std=0.10, lag_mean=0.05, lag_std=0.08, tempo_std=4.0, sensor_noise=1.0),
}


def sample_subjects(
    key: PRNGKeyArray, n: int, *, skill: Float[ArrayLike, " S"] | Float[ArrayLike, ""] | float | None = None
) -> list[Subject]:
    """A population of ``n`` leaders; ``skill`` in [0, 1] (0 = novice like C, 1 = expert like A).

    Args:
        key: PRNG key (skills when drawn, and each subject's own variation around the
            skill-interpolated parameters).
        n: number of subjects ``S``.
        skill: a scalar, an ``[S]`` array, or None (uniform in [0, 1]).
    """
    n = check_int("n", n, lo=1)
    k_skill, k_var = jax.random.split(key)
    if skill is None:
        skill = np.asarray(jax.random.uniform(k_skill, (n,)))
    skill = np.broadcast_to(np.asarray(skill, np.float64), (n,))
    if np.any(~np.isfinite(skill)) or np.any((skill < 0) | (skill > 1)):
        raise ValueError("skill must lie in [0, 1]")
    lo, hi = SUBJECTS["C"], SUBJECTS["A"]
    jitter = np.asarray(jax.random.normal(k_var, (n, len(_FIELDS))))
    out = []
    for i in range(n):
        vals = {}
        for j, f in enumerate(_FIELDS):
            a, b = getattr(lo, f), getattr(hi, f)
            v = a + skill[i] * (b - a)
            if f not in ("stiffness", "damping", "tempo_bpm"):
                v *= float(np.exp(0.1 * jitter[i, j]))  # +-10 % individual variation
            vals[f] = float(v)
        vals["distinctness"] = min(1.0, vals["distinctness"])
        out.append(Subject(f"P{i:03d}", **vals).check())
    return out


class TrialParams(NamedTuple):
    """Per-world (one dance) parameters, all arrays; the step plan is padded to ``steps``
    entries (``k_max`` of :func:`draw_trial`: the longest sequence of the batch). Batched over
    worlds (``W`` leading) for ``run_worlds``."""

    steps: Int[Array, " steps"]  # int32 (padding repeats the last step)
    start_times: Float[Array, " steps+1"]  # s (padding repeats the end time)
    start_poses: Float[Array, "steps+1 3"]  # leader pose at each step start
    n_steps: Int[Array, ""]  # int32: real steps
    lag: Float[Array, ""]  # s
    lead_time: Float[Array, ""]  # s
    lead_amp: Float[Array, " steps+1"]  # N, per boundary (index k = boundary into step k)
    lead_dir: Float[Array, "steps+1 2"]  # unit push direction in the leader's start frame of step k
    twist: Float[Array, " steps+1"]  # N m
    jitter: Float[Array, " steps+1"]  # s
    stiffness: Float[Array, ""]  # N/m
    damping: Float[Array, ""]  # N s/m
    sensor_noise: Float[Array, ""]  # N (per 1 kHz sample)


def _initial_direction(step: Step) -> np.ndarray:
    p = np.asarray(step_pose(int(step), 0.05))[:2]
    return p / np.linalg.norm(p) if np.linalg.norm(p) > 0 else np.array([1.0, 0.0])


_INIT_DIR = np.stack([_initial_direction(s) for s in Step]).astype(np.float32)  # [5, 2]
_TURN_SIGN = np.sign([STEP_GEOMETRY[s].turn for s in Step]).astype(np.float32)
_GENERIC_DIR = np.array([1.0, 0.0], np.float32)  # a vague lead: "go" forward


class TrialNormals(NamedTuple):
    """One trial's standard-normal draws (float32), from :func:`trial_normals`; batched over
    worlds (``W`` leading) for :func:`trials_from_normals`."""

    tempo: Float[ArrayLike, ""]
    lag: Float[ArrayLike, ""]
    amp: Float[ArrayLike, " steps+1"]
    dir: Float[ArrayLike, " steps+1"]
    jitter: Float[ArrayLike, " steps+1"]


def trial_normals(key: PRNGKeyArray, k_max: int) -> TrialNormals:
    """The random part of one trial: its key split five ways, one standard normal draw each
    (tempo, lag, then one per boundary for amplitude, direction and timing). Traceable, so
    ``sim.plan_worlds`` draws every world in one ``jit(vmap)``."""
    k_tempo, k_lag, k_amp, k_dir, k_jit = jax.random.split(key, 5)
    shape = (k_max + 1,)
    return TrialNormals(
        tempo=jax.random.normal(k_tempo), lag=jax.random.normal(k_lag), amp=jax.random.normal(k_amp, shape),
        dir=jax.random.normal(k_dir, shape), jitter=jax.random.normal(k_jit, shape),
    )


def _padded_poses(steps: tuple[int, ...], k_max: int) -> np.ndarray:
    poses = sequence_start_poses(steps)
    return np.concatenate([poses, np.repeat(poses[-1:], k_max - len(steps), 0)])


def trials_from_normals(
    subjects: Sequence[Subject],
    sequences: Sequence[Sequence[int]],
    subject: Int[np.ndarray, " W"],
    sequence: Int[np.ndarray, " W"],
    z: TrialNormals,
) -> TrialParams:
    """Every world's trial parameters from its normal draws, vectorised over worlds on the host.

    Args:
        subjects: the leaders; world ``w`` is led by ``subjects[subject[w]]``.
        sequences: the step sequences (valid, step values); world ``w`` dances
            ``sequences[sequence[w]]``.
        subject, sequence: per world, indices into ``subjects`` and ``sequences``.
        z: per world, :func:`trial_normals` (``W`` leading, host or device arrays), drawn with
            ``k_max`` = the longest sequence (or more).

    Returns:
        ``TrialParams`` with ``W`` leading on every field (device arrays). World ``w`` equals
        ``draw_trial`` of its key, bit for bit: the arithmetic is that of a single trial, in
        the same dtypes (float64 for tempo, durations, start times and lag; float32, as
        ``python float * float32 array`` computes it, for the lead), broadcast over worlds.
    """
    z = TrialNormals(*(np.asarray(x) for x in z))
    w_count, kp1 = z.amp.shape
    k_max = kp1 - 1
    subject, sequence = np.asarray(subject), np.asarray(sequence)

    def par(f):  # [W] float64: the subject parameter of every world
        return np.array([getattr(s, f) for s in subjects], np.float64)[subject]

    def par32(f):  # [W, 1]: a Python float times a float32 array is rounded to float32 first
        return par(f).astype(np.float32)[:, None]

    seqs = [tuple(int(x) for x in s) for s in sequences]
    n = np.array([len(s) for s in seqs], np.int64)[sequence]
    padded = np.array([list(s) + [s[-1]] * (k_max - len(s)) for s in seqs], np.int64)[sequence]  # [W, K]
    poses_of = {s: _padded_poses(s, k_max) for s in dict.fromkeys(seqs)}  # once per distinct sequence
    poses = np.stack([poses_of[s] for s in seqs])[sequence]  # [W, K + 1, 3] float64

    tempo = par("tempo_bpm") + par("tempo_std") * z.tempo.astype(np.float64)
    tempo = np.maximum(tempo, 0.5 * par("tempo_bpm"))
    dur = BEATS_PER_MEASURE * 60.0 / tempo  # measure_duration, per world (tempo > 0 here)
    ks = np.arange(kp1)
    starts = np.minimum(ks, n[:, None]) * dur[:, None]
    nxt = np.concatenate([padded, padded[:, -1:]], 1)  # step entered at boundary k
    d32 = par32("distinctness")[..., None]
    base_dir = d32 * _INIT_DIR[nxt] + (1 - par("distinctness")).astype(np.float32)[:, None, None] * _GENERIC_DIR
    base_dir /= np.linalg.norm(base_dir, axis=-1, keepdims=True)
    ang = par32("dir_std") * z.dir
    c, sn = np.cos(ang), np.sin(ang)
    bx, by = base_dir[..., 0], base_dir[..., 1]
    lead_dir = np.stack([c * bx - sn * by, sn * bx + c * by], -1)
    amp = np.maximum(0.0, 1.0 + par32("amp_std") * z.amp)
    valid_b = (ks >= 1) & (ks < n[:, None])  # real boundaries only
    lead_amp = np.where(valid_b, par32("lead_gain") * amp, np.float32(0.0))
    twist = np.where(valid_b, par32("twist_gain") * amp * _TURN_SIGN[nxt] * d32[..., 0], np.float32(0.0))
    jitter = par32("jitter_std") * z.jitter
    lag = par("lag_mean") + par("lag_std") * z.lag.astype(np.float64)
    f32 = lambda x: jnp.asarray(np.asarray(x, np.float64).astype(np.float32))  # noqa: E731
    return TrialParams(
        steps=jnp.asarray(padded.astype(np.int32)), start_times=f32(starts), start_poses=f32(poses),
        n_steps=jnp.asarray(n.astype(np.int32)), lag=f32(lag), lead_time=f32(par("lead_time")),
        lead_amp=jnp.asarray(lead_amp), lead_dir=jnp.asarray(lead_dir), twist=jnp.asarray(twist),
        jitter=jnp.asarray(jitter), stiffness=f32(par("stiffness")), damping=f32(par("damping")),
        sensor_noise=f32(par("sensor_noise")),
    )


def draw_trial(key: PRNGKeyArray, subject: Subject, steps: Sequence[int], k_max: int) -> TrialParams:
    """Draw one trial's variation (tempo, lag, per-boundary lead) with an explicit key.

    Args:
        key: PRNG key of this trial.
        subject: the leader.
        steps: the dance's step values (a valid sequence).
        k_max: length the plan is padded to (``>= len(steps)``).
    """
    k_max = check_int("k_max", k_max, lo=len(steps))
    z = jax.tree.map(lambda x: np.asarray(x)[None], trial_normals(key, k_max))
    one = np.zeros(1, np.int64)
    return jax.tree.map(lambda x: x[0], trials_from_normals([subject], [tuple(steps)], one, one, z))


def leader_pose(tp: TrialParams, t: Scalar) -> Float[Array, " 3"]:
    """The leader's planned world pose at time ``t`` (s, traceable); after the last step he
    stands where it ended.

    The step index is clipped to the world's own last step (``n_steps - 1``), not to the
    padded plan's: a world padded to a longer batch sequence used to take its padding entry
    after its end, i.e. its last step once more from its end pose, a 0.3-0.45 m jump of the
    hands ``lag`` before the end (hundreds of newtons in the tail; fixed with the closed loop,
    whose peak force of the last step it polluted). Worlds that are not padded are unchanged
    bit for bit."""
    k = jnp.clip(jnp.searchsorted(tp.start_times, t, side="right") - 1, 0, jnp.minimum(tp.n_steps, tp.steps.shape[0]) - 1)
    dur = jnp.maximum(tp.start_times[k + 1] - tp.start_times[k], 1e-6)
    phase = jnp.where(k < tp.n_steps, (t - tp.start_times[k]) / dur, 1.0)
    local = step_pose(tp.steps[k], jnp.clip(phase, 0.0, 1.0))
    return compose(tp.start_poses[k], local)


def reference_pose(tp: TrialParams, t: Scalar) -> Float[Array, " 3"]:
    """Where the follower (robot base) should be at time ``t`` (s)."""
    return follower_pose(leader_pose(tp, t))


def _smooth(x):
    x = jnp.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def lead_wrench(tp: TrialParams, t: Scalar) -> Float[Array, " 3"]:
    """The leader's intentional push ``(fx, fy, tau_z)`` in the world frame at time ``t``."""
    bt = tp.start_times + tp.jitter  # boundary times as this leader times them
    rise = _smooth((t - (bt - tp.lead_time)) / tp.lead_time)  # ramps up before the boundary
    fall = 1.0 - _smooth((t - bt) / 0.25)  # released over 0.25 s after it
    prof = rise * fall * tp.lead_amp  # [K + 1]
    yaw = tp.start_poses[:, 2]  # leader heading at each boundary
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    dx, dy = tp.lead_dir[:, 0], tp.lead_dir[:, 1]
    fx = jnp.sum(prof * (c * dx - s * dy))
    fy = jnp.sum(prof * (s * dx + c * dy))
    tz = jnp.sum(rise * fall * tp.twist)
    return jnp.stack([fx, fy, tz])


def hand_target(geom: Geometry, tp: TrialParams, t: Scalar) -> tuple[Float[Array, " 3"], Float[Array, " 3"]]:
    """Rest pose and velocity of the leader's hands (as the follower pose they ask for).

    Args:
        geom: the model's hold geometry (the arms' rotational lever).
        tp: this world's trial parameters.
        t: time (s).

    Returns:
        ``(pose, vel)``: the follower pose at ``t + lag`` offset by the lead push divided by
        the arm stiffness (so the spring alone transmits the lead to the robot), and its
        time derivative.
    """
    def pose_at(tt):
        ref = reference_pose(tp, tt + tp.lag)
        lw = lead_wrench(tp, tt)
        rot_stiff = tp.stiffness * geom.rot_stiffness_arm  # N m/rad: the same arms at the hold point
        return ref + jnp.stack([lw[0] / tp.stiffness, lw[1] / tp.stiffness, lw[2] / rot_stiff])

    pose, vel = jax.jvp(pose_at, (t,), (jnp.ones_like(t),))
    return pose, vel
