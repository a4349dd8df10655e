"""Knowledge: the waltz steps, the transition rules between them and their trajectories.

This is the first CAST module of the paper (paper.md, "The robot and its control
architecture"). Everything here is static data plus pure, jit-friendly functions.

Step geometry (one waltz measure = 3 beats; poses are planar ``(x, y, yaw)``, metres and
radians, in the frame the *leader* has at the start of the step: +x = the leader's forward,
+y = the leader's left, yaw counter-clockwise):

===== ==================== ======================= ==========================================
step  net displacement     net turn                why
===== ==================== ======================= ==========================================
CCL   +0.30 fwd, +0.20 lft 0                       closed change: forward, side, close; no turn
CCR   -0.30 fwd, -0.20 lft 0                       mirror of CCL (back and to the right), so
                                                   CCL->CCR returns the couple to its start
NT    arc, 0.45 m chord    -90 deg (right, CW)     natural turn = turn to the right while
                                                   travelling forward
RT    arc, 0.45 m chord    +90 deg (left, CCW)     reverse turn = turn to the left, travelling
ST    +0.10 fwd, -0.10 lft -90 deg (right)         square turn: a quarter turn almost on the
                                                   spot (box step)
===== ==================== ======================= ==========================================

Every step follows a minimum-jerk time law ``s(phi) = 10 phi^3 - 15 phi^4 + 6 phi^5`` along
its path, so the pose, its velocity and its acceleration are continuous across chained steps
(velocity and acceleration are zero at every step boundary, where the leader's weight change
happens). Turning steps move along a circular arc whose tangent at the start is the leader's
heading; the heading follows the arc's tangent, so a turn ends facing along the arc.

The follower (the robot, female role) stands ``HOLD_DISTANCE`` in front of the leader and faces
him: her pose is the leader's pose composed with ``(HOLD_DISTANCE, 0, pi)``.
"""

from __future__ import annotations

import enum
import functools
from collections.abc import Sequence
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

__all__ = [
    "Step",
    "STOP",
    "Decision",
    "Outcome",
    "WALTZ",
    "Transition",
    "N_TRANSITIONS",
    "successors",
    "transition_index",
    "candidate_table",
    "PAPER_SEQUENCES",
    "check_sequence",
    "StepGeometry",
    "STEP_GEOMETRY",
    "HOLD_DISTANCE",
    "BEATS_PER_MEASURE",
    "measure_duration",
    "step_pose",
    "compose",
    "sequence_start_poses",
    "follower_pose",
]


class Step(enum.IntEnum):
    """The five waltz steps of the paper (Fig. 1). Values index arrays."""

    CCL = 0
    CCR = 1
    NT = 2
    RT = 3
    ST = 4

    @property
    def full_name(self) -> str:
        return _FULL_NAMES[self]

    @classmethod
    def parse(cls, value: "Step | str | int") -> "Step":
        """Accept a Step, its short name (``"CCL"``) or its index; anything else is an error."""
        if isinstance(value, Step):
            return value
        if isinstance(value, str):
            try:
                return cls[value.strip().upper()]
            except KeyError:
                raise ValueError(
                    f"unknown step {value!r}; known steps: {', '.join(s.name for s in cls)}"
                ) from None
        if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
            if 0 <= int(value) < len(cls):
                return cls(int(value))
        raise ValueError(f"unknown step {value!r}; known steps: {', '.join(s.name for s in cls)}")


_FULL_NAMES = {
    Step.CCL: "closed change left",
    Step.CCR: "closed change right",
    Step.NT: "natural turn",
    Step.RT: "reverse turn",
    Step.ST: "square turn",
}


class Decision(enum.IntEnum):
    """The Evaluator's outputs besides a step, as encoded in decision arrays (steps are 0..4)."""

    STOP = -1  # it cannot decide (paper eq. 3): the robot stops dancing
    NOT_REACHED = -2  # closed loop: the dance ended before this transition


STOP = Decision.STOP
"""The Evaluator's "cannot decide" output (paper eq. 3). Encoded as ``-1`` in arrays."""


class Outcome(enum.IntEnum):
    """What a decision turned out to be, against the step the leader led (Tables I and II).

    The one encoding of outcomes: metrics count them, figures colour them by these values.
    """

    SUCCESS = 0
    STOP = 1
    MISTAKE = 2

    @property
    def label(self) -> str:
        return "STOP" if self is Outcome.STOP else self.name.lower()


class Transition(NamedTuple):
    prev: Step
    next: Step

    def __str__(self) -> str:  # "CCL->NT"
        return f"{self.prev.name}->{self.next.name}"


# The 12 transitions of Fig. 1, in the paper's order; this order is the engine's model index.
WALTZ: tuple[Transition, ...] = tuple(
    Transition(Step[a], Step[b])
    for a, b in (
        ("CCL", "NT"), ("CCL", "ST"), ("CCL", "CCR"),
        ("CCR", "RT"), ("CCR", "CCL"),
        ("NT", "CCR"), ("NT", "NT"), ("NT", "ST"),
        ("RT", "CCL"), ("RT", "RT"),
        ("ST", "CCL"), ("ST", "RT"),
    )
)
N_TRANSITIONS = len(WALTZ)
_TRANSITION_INDEX = {t: i for i, t in enumerate(WALTZ)}


def successors(step: Step | str | int) -> tuple[Step, ...]:
    """The steps allowed after ``step``, in the fixed order of ``WALTZ``."""
    s = Step.parse(step)
    return tuple(t.next for t in WALTZ if t.prev == s)


def transition_index(prev: Step | str | int, nxt: Step | str | int) -> int:
    """Index of the transition ``prev -> nxt`` in ``WALTZ`` (the engine's model axis)."""
    t = Transition(Step.parse(prev), Step.parse(nxt))
    try:
        return _TRANSITION_INDEX[t]
    except KeyError:
        raise ValueError(
            f"transition {t} breaks the waltz rules; after {t.prev.name} come "
            f"{', '.join(s.name for s in successors(t.prev))}"
        ) from None


@functools.cache
def candidate_table() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Padded per-step candidate tables for batched evaluation.

    Returns:
        ``(model_idx, next_step, valid)``, each ``[n_steps, K_max]``: for previous step ``s``,
        column ``k`` is its k-th successor's model index in ``WALTZ`` and step value; padding
        columns have ``valid = False`` (and index 0).
    """
    k_max = max(len(successors(s)) for s in Step)
    model_idx = np.zeros((len(Step), k_max), np.int32)
    next_step = np.zeros((len(Step), k_max), np.int32)
    valid = np.zeros((len(Step), k_max), bool)
    for s in Step:
        for k, n in enumerate(successors(s)):
            model_idx[s, k] = transition_index(s, n)
            next_step[s, k] = int(n)
            valid[s, k] = True
    for a in (model_idx, next_step, valid):
        a.setflags(write=False)  # cached: shared by every caller
    return model_idx, next_step, valid


PAPER_SEQUENCES: dict[str, tuple[Step, ...]] = {
    "sequence1": tuple(Step[n] for n in "CCL NT CCR RT CCL ST CCL CCR CCL".split()),
    "sequence2": tuple(Step[n] for n in "NT NT ST RT RT".split()),
}


def check_sequence(steps: Sequence[Step | str | int]) -> tuple[Step, ...]:
    """Parse a step sequence and check every consecutive pair against the waltz rules."""
    parsed = tuple(Step.parse(s) for s in steps)
    if len(parsed) < 2:
        raise ValueError(f"a step sequence needs at least 2 steps, got {len(parsed)}")
    for a, b in zip(parsed[:-1], parsed[1:]):
        transition_index(a, b)  # raises with a clear message
    return parsed


# ----------------------------------------------------------------------------- trajectories

HOLD_DISTANCE = 0.40
"""Distance (m) between leader and follower centres in closed dance hold."""

BEATS_PER_MEASURE = 3


def measure_duration(tempo_bpm: float) -> float:
    """Seconds per waltz measure (3 beats) at ``tempo_bpm`` beats per minute."""
    if not tempo_bpm > 0:
        raise ValueError(f"tempo must be positive, got {tempo_bpm}")
    return BEATS_PER_MEASURE * 60.0 / tempo_bpm


class StepGeometry(NamedTuple):
    """Net motion of one step in the leader's start frame. ``turn`` in radians."""

    dx: float
    dy: float
    turn: float


_ARC_CHORD = 0.45


def _arc(turn: float) -> StepGeometry:
    # Chord of a circular arc of turning angle `turn` starting tangent to +x.
    half = abs(turn) / 2.0
    return StepGeometry(_ARC_CHORD * np.cos(half), np.sign(turn) * _ARC_CHORD * np.sin(half), turn)


STEP_GEOMETRY: dict[Step, StepGeometry] = {
    Step.CCL: StepGeometry(0.30, 0.20, 0.0),
    Step.CCR: StepGeometry(-0.30, -0.20, 0.0),
    Step.NT: _arc(-np.pi / 2),
    Step.RT: _arc(np.pi / 2),
    Step.ST: StepGeometry(0.10, -0.10, -np.pi / 2),
}

# Array form (indexed by Step value) for jit: [5, 3] (dx, dy, turn) and an "arc" flag.
_GEOM = np.array([STEP_GEOMETRY[s] for s in Step], np.float64)
_IS_ARC = np.array([s in (Step.NT, Step.RT) for s in Step])


def _min_jerk(phi):
    phi = jnp.clip(phi, 0.0, 1.0)
    return phi**3 * (10.0 - 15.0 * phi + 6.0 * phi**2)


def step_pose(step, phase):
    """Leader's pose during ``step`` at ``phase`` in [0, 1], in the step's start frame.

    Args:
        step: step index (int or int array; broadcasts with ``phase``), traceable.
        phase: fraction of the measure elapsed, clipped to [0, 1], traceable.

    Returns:
        ``[..., 3]`` array ``(x, y, yaw)``.
    """
    phase = jnp.asarray(phase)
    dtype = phase.dtype if jnp.issubdtype(phase.dtype, jnp.floating) else jnp.float32
    geom = jnp.asarray(_GEOM, dtype)[step]
    is_arc = jnp.asarray(_IS_ARC)[step]
    s = _min_jerk(phase.astype(dtype))
    dx, dy, turn = geom[..., 0], geom[..., 1], geom[..., 2]
    # Arc: radius r = chord / (2 sin(|turn|/2)); point at angle turn*s along it.
    safe_turn = jnp.where(is_arc, turn, 1.0)
    radius = _ARC_CHORD / (2.0 * jnp.sin(jnp.abs(safe_turn) / 2.0)) * jnp.sign(safe_turn)
    ang = safe_turn * s
    arc_x = radius * jnp.sin(ang)
    arc_y = radius * (1.0 - jnp.cos(ang))
    x = jnp.where(is_arc, arc_x, dx * s)
    y = jnp.where(is_arc, arc_y, dy * s)
    yaw = turn * s
    return jnp.stack([x, y, yaw], axis=-1)


def compose(pose_a, pose_b):
    """SE(2) composition: ``pose_b`` expressed in the frame ``pose_a`` (both ``[..., 3]``)."""
    xa, ya, ta = pose_a[..., 0], pose_a[..., 1], pose_a[..., 2]
    xb, yb, tb = pose_b[..., 0], pose_b[..., 1], pose_b[..., 2]
    c, s = jnp.cos(ta), jnp.sin(ta)
    return jnp.stack([xa + c * xb - s * yb, ya + s * xb + c * yb, ta + tb], axis=-1)


def sequence_start_poses(steps: Sequence[Step | str | int]) -> np.ndarray:
    """World pose of the leader at the start of each step of a chained sequence.

    Returns:
        ``[len(steps) + 1, 3]`` float64: entry ``i`` is where step ``i`` starts (the last entry
        is where the sequence ends). The first step starts at the origin facing +x.
    """
    parsed = [Step.parse(s) for s in steps]
    poses = np.zeros((len(parsed) + 1, 3))
    for i, s in enumerate(parsed):
        end_local = np.asarray(step_pose(int(s), 1.0), np.float64)
        poses[i + 1] = np.asarray(compose(jnp.asarray(poses[i]), jnp.asarray(end_local)), np.float64)
    return poses


def follower_pose(leader_pose):
    """The follower's pose facing the leader in dance hold (``[..., 3]``)."""
    leader_pose = jnp.asarray(leader_pose)
    hold = jnp.asarray([HOLD_DISTANCE, 0.0, jnp.pi], leader_pose.dtype)
    return compose(leader_pose, jnp.broadcast_to(hold, leader_pose.shape))
