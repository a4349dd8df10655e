"""Planning a simulation: which worlds it has and every world's trial parameters, before any physics.

One world = one dance (subject x step sequence x trial). :func:`plan_worlds` resolves the
subjects and the step sequences, derives every world's keys from the simulation's key and draws
its trial (:mod:`sim.human`), all worlds at once; :class:`WorldPlan` is the result, in the order
every later stage keeps (subject-major, then sequence, then trial). :func:`boundary_samples` is
the plan's step boundaries at a recording rate, in samples, as the Dataset has them.

Imports: JAX, NumPy, ``danceestim`` (the Knowledge's sequence check, validation) and
:mod:`sim.human`; no physics (neither MuJoCo nor MJX).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, Int, PRNGKeyArray

from danceestim.knowledge import Step, check_sequence
from danceestim.sim import human
from danceestim.sim._shapes import WorldKeys
from danceestim.validation import check_int, check_key

__all__ = ["PLAN_CHUNK", "Sequences", "Subjects", "WorldPlan", "boundary_samples", "plan_worlds"]

Subjects = str | human.Subject | Sequence[str | human.Subject]
Sequences = Mapping[str, Sequence[Step | str | int]] | Sequence[Sequence[Step | str | int]]

PLAN_CHUNK = 1024  # worlds per compiled draw call: one compile per padded sequence length, any number of worlds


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


@partial(jax.jit, static_argnames=("k_max",))
def _draw_worlds(
    key: PRNGKeyArray, subject: Int[Array, " W"], sequence: Int[Array, " W"], trial: Int[Array, " W"], k_max: int
) -> tuple[human.TrialNormals, WorldKeys]:
    """Every world's normal draws and sensor-noise key in one call: world ``(i, j, trial)``'s
    key is ``fold_in`` of ``i``, ``j`` and ``trial``, split into its trial and noise keys.

    ``lax.map`` over worlds, not ``vmap``: the same draws bit for bit, but vmap's ``(W, K)``
    threefry takes ~3 s to compile on a 2-core host where the per-world loop takes ~0.9 s, and
    at ~10 us a world the run is small beside either."""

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
    NumPy, with each sequence's start poses computed once. World ``w`` is exactly what
    :func:`sim.human.draw_trial` draws from its key.

    Args:
        subjects, sequences, n_trials: as for :func:`sim.simulate`.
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


def boundary_samples(plan: WorldPlan, rate: float) -> np.ndarray:
    """Every world's boundaries in recorded samples at ``rate`` Hz, as the Dataset has them
    (``round(start_times * rate)``, padding included): ``[W, K + 1]`` int32."""
    return np.round(np.asarray(plan.trials.start_times) * rate).astype(np.int32)  # float32 * rate, as per world
