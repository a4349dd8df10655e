"""Synthetic human leaders: subjects, their trial-to-trial variation, and their hand motion.

A leader holds the robot's upper body in dance frame; his hands are a spring-damper (see
``controller.coupling_wrench``) whose rest pose is where the follower should be, taken from the
Knowledge trajectories, *plus the lead*. Every dance starts with a lead-in: one measure
(:data:`LEAD_IN_MEASURES`) of :func:`lead_in_step` of its first step (a legal predecessor,
always a closed change), danced and recorded before the dance's first step (the Dataset's
``boundaries[0]``) but not one of its steps, so the first estimated transition starts from
steady dancing like every later one (the robot itself starts from rest at ``t = 0``, one measure
earlier).

The lead into step ``k`` (the lead-in's boundary included) has two parts, each a push rising
over ``lead_time`` and released over 0.25 s after its peak, scaled by a per-boundary amplitude
factor (``amp_std``), rotated by a per-boundary direction error (``dir_std``) and shifted by a
per-boundary timing error (``jitter_std``):

* the step's own lead, ``distinctness`` of it: ``lead_gain`` newtons (against a rigid robot:
  the hands ``lead_gain / stiffness`` ahead) in the direction the step starts moving, and for
  turns a twist of ``twist_gain`` N m, the leader turning his frame about *his own* axis (the
  hold point moves sideways with it, so a reverse turn's twist pushes the follower to the
  leader's left, the way a closed change left goes); it peaks ``intent_advance`` seconds before
  the boundary (a novice shows where he means to go before he commits), its strength varies
  per boundary by ``intent_std``;
* the vague lead, ``1 - distinctness`` of it: the mean of the own leads of every candidate
  successor of the step being left, the same whatever comes next, peaking at the boundary.

The whole hand trajectory also runs ``lag`` seconds ahead of (or behind) the music, drawn per
trial, at a per-trial tempo.

Parameter choices: A and B by physical reasoning, C calibrated (``experiments.calibrate``, see
the README's "Calibration"):

* arm stiffness 1500 N/m and damping 120 N s/m: measured human arm endpoint stiffness in
  relaxed posture is a few hundred to ~2000 N/m;
* lead size: the paper's novice C applied 40-60 N of Fy at CCR->CCL and 30-50 N at CCR->RT at
  the transition (Sec. V-C); the robot's Motion Generator (``controller``) transmits about 0.57
  of a rigid-equivalent lead at the boundary, so leads of 100-200 N rigid-equivalent, the hands
  7-13 cm ahead of the planned hold, give 40-90 N of |F_xy| there. The experienced A and B lead
  with ~100-110 N (a ~7 cm lead), fully distinct at the boundary, 8-12 % amplitude and
  0.04-0.06 rad direction variation, 20-30 ms timing jitter, starting ~0.3 s (half a beat at
  90 bpm) before it: their CCR->CCL and CCR->RT leads are clearly apart in Fy (Fig. 12);
* the novice C leads mostly vaguely at the boundary (a fifth of it his own lead), so his
  instantaneous forces overlap between candidates (Fig. 13), while his own lead comes a little
  early (~70 ms) and very unevenly (70 % strength variation); his hands lag the music by
  50 +- 76 ms from trial to trial, his timing per boundary varies by ~30 ms;
* tempo 90 bpm (a slow waltz, 2 s a measure), trial std 1-2 bpm; sensor noise 0.5-1 N.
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
    WALTZ,
    Step,
    compose,
    follower_pose,
    sequence_start_poses,
    step_pose,
    successors,
)
from danceestim.shapes import ArrayLike
from danceestim.sim._shapes import Scalar
from danceestim.sim.model import Geometry
from danceestim.validation import as_array, check_int, check_key

__all__ = [
    "LEAD_IN_MEASURES",
    "PARAMETERS",
    "SUBJECTS",
    "Subject",
    "TrialNormals",
    "TrialParams",
    "draw_trial",
    "hand_target",
    "lead_in_pose",
    "lead_in_step",
    "lead_wrench",
    "leader_pose",
    "reference_pose",
    "sample_subjects",
    "trial_normals",
    "trials_from_normals",
]


@dataclasses.dataclass(frozen=True)
class Subject:
    """Parameters of a synthetic leader (units: s, N, rad, bpm)."""

    name: str
    lead_time: float = 0.30
    lead_gain: float = 30.0
    twist_gain: float = 6.0  # N m of yaw lead for turning steps
    distinctness: float = 1.0
    intent_advance: float = 0.0  # s: the step's own lead peaks this long before the boundary
    intent_std: float = 0.0  # relative per-boundary variation of the step's own lead (1 + std z, >= 0)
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

    def check(self) -> Subject:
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


PARAMETERS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(Subject) if f.name != "name")
"""The numeric parameters of a :class:`Subject` (every field but its name), in field order."""
_FIELDS = PARAMETERS  # the name experiments.calibrate imports

SUBJECTS: dict[str, Subject] = {
    "A": Subject("A", lead_time=0.30, lead_gain=110.0, twist_gain=4.0, distinctness=1.0, amp_std=0.08,
                 dir_std=0.04, jitter_std=0.02, lag_std=0.02, tempo_std=1.0, sensor_noise=0.5),
    "B": Subject("B", lead_time=0.28, lead_gain=100.0, twist_gain=4.0, distinctness=0.9, amp_std=0.12,
                 dir_std=0.06, jitter_std=0.03, lag_std=0.03, tempo_std=2.0, sensor_noise=0.5),
    # C: calibrated (experiments/calibrate.py, calibration seed 0, every candidate a paper run, the finalists
    # 8 runs each; README "Calibration"); lag_mean and sensor_noise were not searched
    "C": Subject("C", lead_time=0.2127, lead_gain=162.2578, twist_gain=5.1482, distinctness=0.2001,
                 intent_advance=0.0684, intent_std=0.6897, amp_std=0.0933, dir_std=0.0291, jitter_std=0.0285,
                 lag_mean=0.05, lag_std=0.0756, tempo_std=1.0, sensor_noise=1.0),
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
    check_key("key", key)
    k_skill, k_var = jax.random.split(key)
    if skill is None:
        skill = np.asarray(jax.random.uniform(k_skill, (n,)))
    skill = as_array("skill", skill)
    if skill.dtype.kind not in "fiu":
        raise TypeError(f"skill must be real numbers in [0, 1], got dtype {skill.dtype}")
    if skill.ndim > 1 or (skill.ndim == 1 and len(skill) != n):
        raise ValueError(f"skill must be a scalar or one value per leader ([{n}]), got shape {skill.shape}")
    skill = np.broadcast_to(skill.astype(np.float64), (n,))
    if np.any(~np.isfinite(skill)) or np.any((skill < 0) | (skill > 1)):
        raise ValueError("skill must lie in [0, 1]")
    lo, hi = SUBJECTS["C"], SUBJECTS["A"]
    jitter = np.asarray(jax.random.normal(k_var, (n, len(PARAMETERS))))
    out = []
    for i in range(n):
        vals = {}
        for j, f in enumerate(PARAMETERS):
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
    start_times: Float[Array, " steps+1"]  # s (padding repeats the end time); start_times[0] = the lead-in's length
    start_poses: Float[Array, "steps+1 3"]  # leader pose at each step start
    lead_in: Int[Array, ""]  # int32: the step the couple dances before steps[0] (recorded, not evaluated)
    lead_in_pose: Float[Array, " 3"]  # leader pose where the lead-in starts (it ends at start_poses[0])
    n_steps: Int[Array, ""]  # int32: real steps
    lag: Float[Array, ""]  # s
    lead_time: Float[Array, ""]  # s
    lead_amp: Float[Array, " steps+1"]  # N, per boundary (index k = boundary into step k; 0: out of the lead-in)
    lead_dir: Float[Array, "steps+1 2"]  # the step's own push direction x distinctness, leader's start frame of step k
    twist: Float[Array, " steps+1"]  # N m: the step's own twist x distinctness
    vague_dir: Float[Array, "steps+1 2"]  # the vague push (mean of the candidates' directions) x (1 - distinctness)
    vague_twist: Float[Array, " steps+1"]  # N m: the candidates' mean twist x (1 - distinctness)
    intent_advance: Float[Array, ""]  # s: the step's own part peaks this long before the boundary
    jitter: Float[Array, " steps+1"]  # s
    stiffness: Float[Array, ""]  # N/m
    damping: Float[Array, ""]  # N s/m
    sensor_noise: Float[Array, ""]  # N (per 1 kHz sample)


def _initial_direction(step: Step) -> np.ndarray:
    p = np.asarray(step_pose(int(step), 0.05))[:2]
    return p / np.linalg.norm(p) if np.linalg.norm(p) > 0 else np.array([1.0, 0.0])


_INIT_DIR = np.stack([_initial_direction(s) for s in Step]).astype(np.float32)  # [5, 2]
_TURN_SIGN = np.sign([STEP_GEOMETRY[s].turn for s in Step]).astype(np.float32)
# A vague lead out of step p: the mean of the leads of p's candidate successors (push direction
# and twist), the same for every candidate; ``distinctness`` blends each step's own lead with it.
_VAGUE_DIR = np.stack([_INIT_DIR[[int(n) for n in successors(p)]].mean(0) for p in Step]).astype(np.float32)  # [5, 2]
_VAGUE_TWIST = np.array([_TURN_SIGN[[int(n) for n in successors(p)]].mean() for p in Step], np.float32)  # [5]

LEAD_IN_MEASURES = 1
"""Measures the couple dances before a simulated dance's first step (the lead-in): recorded but
not evaluated, so the first estimated transition starts from steady dancing."""


def lead_in_step(first: Step | str | int) -> Step:
    """The lead-in danced before ``first``: its first legal predecessor in ``WALTZ`` order,
    always a closed change (CCR before CCL and RT; CCL before CCR, NT and ST)."""
    first = Step.parse(first)
    for t in WALTZ:
        if t.next == first:
            return t.prev
    raise ValueError(f"no step may precede {first.name}")  # pragma: no cover -- every waltz step has one


def _pose_inverse(p: np.ndarray) -> np.ndarray:
    c, sn = np.cos(p[2]), np.sin(p[2])
    return np.array([-c * p[0] - sn * p[1], sn * p[0] - c * p[1], -p[2]])


def _lead_in_pose(steps: tuple[int, ...]) -> np.ndarray:
    """Leader pose where the lead-in of ``steps`` starts: it ends where ``steps[0]`` starts (the origin)."""
    end = np.asarray(step_pose(int(lead_in_step(steps[0])), 1.0), np.float64)
    return _pose_inverse(end)


class TrialNormals(NamedTuple):
    """One trial's standard-normal draws (float32), from :func:`trial_normals`; batched over
    worlds (``W`` leading) for :func:`trials_from_normals`."""

    tempo: Float[ArrayLike, ""]
    lag: Float[ArrayLike, ""]
    amp: Float[ArrayLike, " steps+1"]
    dir: Float[ArrayLike, " steps+1"]
    jitter: Float[ArrayLike, " steps+1"]
    intent: Float[ArrayLike, " steps+1"]


def trial_normals(key: PRNGKeyArray, k_max: int) -> TrialNormals:
    """The random part of one trial: its key split five ways, one standard normal draw each
    (tempo, lag, then one per boundary for amplitude, direction and timing), and one per
    boundary for the strength of the step's own (early) lead, from ``fold_in(key, 5)``.
    Traceable, so ``sim.plan_worlds`` draws every world in one jitted call."""
    k_tempo, k_lag, k_amp, k_dir, k_jit = jax.random.split(key, 5)
    shape = (k_max + 1,)
    return TrialNormals(
        tempo=jax.random.normal(k_tempo), lag=jax.random.normal(k_lag), amp=jax.random.normal(k_amp, shape),
        dir=jax.random.normal(k_dir, shape), jitter=jax.random.normal(k_jit, shape),
        intent=jax.random.normal(jax.random.fold_in(key, 5), shape),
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
    _, kp1 = z.amp.shape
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
    starts = (np.minimum(ks, n[:, None]) + LEAD_IN_MEASURES) * dur[:, None]  # the lead-in comes first
    lead_in_of = {s: int(lead_in_step(s[0])) for s in dict.fromkeys(seqs)}
    lead_in = np.array([lead_in_of[s] for s in seqs], np.int64)[sequence]  # [W]
    start_pose = np.stack([_lead_in_pose(s) for s in seqs])[sequence]  # [W, 3]
    nxt = np.concatenate([padded, padded[:, -1:]], 1)  # step entered at boundary k
    prev = np.concatenate([lead_in[:, None], padded], 1)[:, :kp1]  # step left at boundary k (0: the lead-in)
    d32 = par32("distinctness")[..., None]
    vague = (1 - par("distinctness")).astype(np.float32)[:, None, None]
    ang = par32("dir_std") * z.dir  # one direction error per boundary, for both parts of the lead
    c, sn = np.cos(ang), np.sin(ang)

    def turned(v):  # [W, K + 1, 2] rotated by the direction error
        return np.stack([c * v[..., 0] - sn * v[..., 1], sn * v[..., 0] + c * v[..., 1]], -1)

    intent = np.maximum(0.0, 1.0 + par32("intent_std") * z.intent)  # [W, K + 1]: the own lead's strength
    lead_dir = turned(d32 * _INIT_DIR[nxt]) * intent[..., None]
    vague_dir = turned(vague * _VAGUE_DIR[prev])
    amp = np.maximum(0.0, 1.0 + par32("amp_std") * z.amp)
    valid_b = ks < n[:, None]  # every boundary into a step, the lead-in's included; none at the end
    lead_amp = np.where(valid_b, par32("lead_gain") * amp, np.float32(0.0))
    twist_amp = np.where(valid_b, par32("twist_gain") * amp, np.float32(0.0))
    twist = twist_amp * (d32[..., 0] * _TURN_SIGN[nxt]) * intent
    vague_twist = twist_amp * (vague[..., 0] * _VAGUE_TWIST[prev])
    jitter = par32("jitter_std") * z.jitter
    lag = par("lag_mean") + par("lag_std") * z.lag.astype(np.float64)
    f32 = lambda x: jnp.asarray(np.asarray(x, np.float64).astype(np.float32))  # noqa: E731
    return TrialParams(
        steps=jnp.asarray(padded.astype(np.int32)), start_times=f32(starts), start_poses=f32(poses),
        lead_in=jnp.asarray(lead_in.astype(np.int32)), lead_in_pose=f32(start_pose),
        n_steps=jnp.asarray(n.astype(np.int32)), lag=f32(lag), lead_time=f32(par("lead_time")),
        lead_amp=jnp.asarray(lead_amp), lead_dir=jnp.asarray(lead_dir), twist=jnp.asarray(twist),
        vague_dir=jnp.asarray(vague_dir), vague_twist=jnp.asarray(vague_twist),
        intent_advance=f32(par("intent_advance")), jitter=jnp.asarray(jitter), stiffness=f32(par("stiffness")),
        damping=f32(par("damping")), sensor_noise=f32(par("sensor_noise")),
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
    padded plan's: a world padded to a longer batch sequence would otherwise take its padding
    entry after its end, i.e. its last step once more from its end pose, a 0.3-0.45 m jump of
    the hands ``lag`` before the end (hundreds of newtons in the tail, and in the closed loop's
    peak force of the last step)."""
    last = jnp.minimum(tp.n_steps, tp.steps.shape[0]) - 1
    k = jnp.clip(jnp.searchsorted(tp.start_times, t, side="right") - 1, 0, last)
    dur = jnp.maximum(tp.start_times[k + 1] - tp.start_times[k], 1e-6)
    phase = jnp.where(k < tp.n_steps, (t - tp.start_times[k]) / dur, 1.0)
    local = step_pose(tp.steps[k], jnp.clip(phase, 0.0, 1.0))
    dancing = compose(tp.start_poses[k], local)
    return jnp.where(t < tp.start_times[0], lead_in_pose(tp, t), dancing)


def lead_in_pose(tp: TrialParams, t: Scalar) -> Float[Array, " 3"]:
    """The leader's pose in the lead-in (``0 <= t <= start_times[0]``; clipped outside): the
    step ``tp.lead_in`` from ``tp.lead_in_pose``, ending where the dance's first step starts."""
    phase = jnp.clip(t / jnp.maximum(tp.start_times[0], 1e-6), 0.0, 1.0)
    return compose(tp.lead_in_pose, step_pose(tp.lead_in, phase))


def reference_pose(tp: TrialParams, t: Scalar) -> Float[Array, " 3"]:
    """Where the follower (robot base) should be at time ``t`` (s)."""
    return follower_pose(leader_pose(tp, t))


def _smooth(x):
    x = jnp.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _profile(t, peak, lead_time):
    """Rises over ``lead_time`` up to ``peak`` (per boundary), released over 0.25 s after it."""
    rise = _smooth((t - (peak - lead_time)) / lead_time)
    fall = 1.0 - _smooth((t - peak) / 0.25)
    return rise * fall


def lead_wrench(tp: TrialParams, t: Scalar) -> Float[Array, " 3"]:
    """The leader's intentional push ``(fx, fy, tau_z)`` in the world frame at time ``t``.

    Two parts per boundary, each a profile rising over ``lead_time`` and released over 0.25 s:
    the step's own lead (``lead_dir``, ``twist``), peaking ``intent_advance`` before the
    boundary as this leader times it, and the vague lead (``vague_dir``, ``vague_twist``: the
    same for every candidate), peaking at it."""
    bt = tp.start_times + tp.jitter  # boundary times as this leader times them
    own = _profile(t, bt - tp.intent_advance, tp.lead_time)  # [K + 1]
    vague = _profile(t, bt, tp.lead_time)
    yaw = tp.start_poses[:, 2]  # leader heading at each boundary
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    dx = own * tp.lead_dir[:, 0] + vague * tp.vague_dir[:, 0]
    dy = own * tp.lead_dir[:, 1] + vague * tp.vague_dir[:, 1]
    fx = jnp.sum(tp.lead_amp * (c * dx - s * dy))
    fy = jnp.sum(tp.lead_amp * (s * dx + c * dy))
    tz = jnp.sum(own * tp.twist + vague * tp.vague_twist)
    return jnp.stack([fx, fy, tz])


def hand_target(geom: Geometry, tp: TrialParams, t: Scalar) -> tuple[Float[Array, " 3"], Float[Array, " 3"]]:
    """Rest pose and velocity of the leader's hands (as the follower pose they ask for).

    Args:
        geom: the model's hold geometry (the arms' rotational lever).
        tp: this world's trial parameters.
        t: time (s).

    Returns:
        ``(pose, vel)``: the follower pose of the leader at ``t + lag``, his frame turned by the
        lead's twist about *his own* vertical axis (``tau_z`` over the arms' rotational
        stiffness ``stiffness * geom.rot_stiffness_arm``: a leader turns his frame, he does not
        rotate the follower about hers; the hold point, ``HOLD_DISTANCE - hold_offset`` in
        front of him, moves sideways with it), then shifted by the lead push over the arm
        stiffness (so the spring alone transmits the lead to the robot); and its time
        derivative.
    """
    def pose_at(tt):
        lp = leader_pose(tp, tt + tp.lag)
        lw = lead_wrench(tp, tt)
        rot_stiff = tp.stiffness * geom.rot_stiffness_arm  # N m/rad: the same arms at the hold point
        turned = compose(lp, jnp.stack([0.0 * lw[2], 0.0 * lw[2], lw[2] / rot_stiff]))
        return follower_pose(turned) + jnp.stack([lw[0] / tp.stiffness, lw[1] / tp.stiffness, 0.0 * lw[2]])

    pose, vel = jax.jvp(pose_at, (t,), (jnp.ones_like(t),))
    return pose, vel
