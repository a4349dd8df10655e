"""A whole simulation: :func:`simulate` (plan, rollouts in chunks, the Dataset) and
:func:`closed_loop_summary`.

:func:`simulate` plans the worlds (:func:`sim.plan.plan_worlds`), runs them in chunks of
``chunk_size`` (memory stays bounded, one compile for all chunks; a progress bar shows the
chunks) open loop (:func:`sim.physics.run_worlds`, or :func:`sim.physics.rollout_native` one
world at a time) or closed loop (:func:`sim.closed_loop.run_closed_worlds`), and assembles the
recorded dances with their labels into a :class:`danceestim.data.Dataset`.

Imports: JAX, NumPy, tqdm, ``danceestim`` (the Dataset, the online core, the closed-loop
counting of :mod:`danceestim.metrics`, validation) and :mod:`sim.closed_loop`,
:mod:`sim.human`, :mod:`sim.model`, :mod:`sim.physics`, :mod:`sim.plan`; the package's
``SIM_VERSION``.
(Not named ``simulate``: a submodule of that name would shadow the function on the package.)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Float, PRNGKeyArray
from tqdm.auto import tqdm

from danceestim import online
from danceestim.data import Dataset
from danceestim.knowledge import Decision
from danceestim.metrics import summarize_closed_loop
from danceestim.sim import SIM_VERSION, human
from danceestim.sim.closed_loop import (
    DETECT_ARM_S,
    DETECT_DISARM_S,
    DETECT_FORCE_N,
    ON_ERROR,
    ClosedLoop,
    ClosedOut,
    run_closed_worlds,
)
from danceestim.sim.model import mj_model
from danceestim.sim.physics import rollout_native, run_worlds
from danceestim.sim.plan import Sequences, Subjects, WorldPlan, boundary_samples, plan_worlds
from danceestim.validation import check_int

__all__ = ["BACKENDS", "BUCKET_S", "MIN_CHUNK_WIDTH", "TAIL_S", "chunk_width", "closed_loop_summary", "simulate"]

TAIL_S = 0.5  # seconds simulated after the last step ends
BUCKET_S = 2.0  # padded dance length is rounded up to a multiple of this (fewer compiles)
# The fewest worlds a compiled MJX call runs: a smaller batch is padded up to it, so every
# simulation of 1-8 dances (tests, notebooks, a robot builder's check) shares one program.
# Measured on a 2-core host (``python benchmarks/sim.py --batches 1 8 --steps 2000
# --plan-worlds --closed-batch 0``): 2,000 physics steps of 8 worlds take 0.045 s against
# 0.019 s for one, while compiling the rollout takes 8-12 s.
MIN_CHUNK_WIDTH = 8
BACKENDS = ("mjx", "native")
_NOT_REACHED = int(Decision.NOT_REACHED)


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
        chunk_size: worlds per compiled MJX call (a smaller simulation runs padded to a bucket
            width, :func:`chunk_width`).
        progress: show a progress bar (default: when more than one chunk).
        estimator: None (open loop: the robot always executes the leader's next step), or a
            fitted method with ``.online_core(rate_hz)`` (``StepEstimator``, ``NeuralNetwork``)
            or an ``online.OnlineCore`` at the recording rate: closed loop, the robot executes
            its own online decisions (:func:`sim.closed_loop.run_closed_worlds`; MJX only). A
            per-subject estimator's subject ids must be this simulation's subject indices.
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
                      closed=(core, on_error, boundary_samples(plan, rate)))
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


def _check_options(backend: str, decimate: int, chunk_size: int) -> tuple[int, int]:
    if backend not in BACKENDS:
        raise ValueError(f"backend must be 'mjx' or 'native', got {backend!r}")
    return check_int("decimate", decimate, lo=1), check_int("chunk_size", chunk_size, lo=1)


def _recorded_length(plan: WorldPlan, rate: float) -> int:
    """Samples every world records: the longest dance plus ``TAIL_S``, rounded up to a multiple
    of ``BUCKET_S`` (one compiled length for many datasets)."""
    ends = np.asarray(plan.trials.start_times[:, -1]).astype(np.float64)
    total_s = BUCKET_S * np.ceil((ends.max() + TAIL_S) / BUCKET_S)
    return round(total_s * rate)


def chunk_width(n_worlds: int, chunk_size: int, n_devices: int = 1) -> int:
    """Worlds per compiled MJX call for a batch of ``n_worlds``: ``chunk_size`` when the batch
    fills it; otherwise ``n_worlds`` rounded up to a bucket (:data:`MIN_CHUNK_WIDTH`, then
    quarter octaves: 8, 10, 12, 14, 16, 20, 24, ...; at most 25 % padding above 8 worlds), so
    batches of nearby sizes share one compiled program. Then rounded up to a multiple of
    ``n_devices`` (the batch is split evenly over them)."""
    width = MIN_CHUNK_WIDTH
    while width < n_worlds:
        width += 1 << max(width.bit_length() - 3, 0)  # a quarter of the octave's start
    width = min(width, chunk_size)
    return width + (-width) % n_devices


def _run_chunks(plan: WorldPlan, n_blocks: int, decimate: int, *, backend: str, chunk_size: int,
                progress: bool | None, closed=None):
    """Every world's F/T: ``chunk_size`` worlds per compiled MJX call (padded to one width,
    :func:`chunk_width`, so one compile), or one native rollout at a time; a progress bar over the chunks. With
    ``closed = (core, on_error, bounds)``: every world's :class:`sim.closed_loop.ClosedOut`
    (host arrays)."""
    r = plan.subject.shape[0]
    forces = np.zeros((r, n_blocks, 6), np.float32)
    outs = []
    size = chunk_size if backend == "mjx" else 1
    chunks = [list(range(a, min(a + size, r))) for a in range(0, r, size)]
    width = chunk_width(r, chunk_size, jax.device_count())  # every process's devices (jax.distributed)
    show = ((len(chunks) > 1) if progress is None else progress) and jax.process_index() == 0
    with tqdm(total=r, desc=f"simulate ({backend})", unit="dance", disable=not show) as bar:
        for idx in chunks:
            if backend == "mjx":
                pad = np.array(idx + [idx[-1]] * (width - len(idx)))
                batch = jax.tree.map(lambda x, pad=pad: x[pad], plan.trials)
                if closed is None:
                    forces[idx] = np.asarray(run_worlds(batch, plan.noise_keys[pad], n_blocks, decimate))[: len(idx)]
                else:
                    core, on_error, bounds = closed
                    loop = ClosedLoop(jnp.asarray(bounds[pad]), jnp.asarray(plan.subject[pad].astype(np.int32)))
                    got = run_closed_worlds(batch, plan.noise_keys[pad], n_blocks, decimate, core, loop, on_error)
                    n_idx = len(idx)
                    outs.append(jax.tree.map(lambda x, n_idx=n_idx: np.asarray(x)[:n_idx], got))
            else:
                w = idx[0]
                tp = jax.tree.map(lambda x, w=w: x[w], plan.trials)
                forces[w] = rollout_native(tp, plan.noise_keys[w], n_blocks=n_blocks, decimate=decimate)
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
    on_time = boundary_samples(plan, rate)
    bounds = np.where(np.arange(on_time.shape[1]) <= n, on_time, -1).astype(np.int32)
    n_samples = np.minimum(n_blocks, np.take_along_axis(bounds, n, 1)[:, 0] + round(TAIL_S * rate)).astype(np.int32)
    key_data = _key_words(key)
    meta = {"backend": backend, "decimate": decimate, "sequence": plan.sequence.tolist(),
            "sequences": [list(s) for s in seqs], "key": key_data, "sim_version": SIM_VERSION,
            "lead_in": {"measures": human.LEAD_IN_MEASURES, "steps": [int(human.lead_in_step(s[0])) for s in seqs]},
            "subjects": {s.name: {f: getattr(s, f) for f in human.PARAMETERS} for s in plan.subjects}}
    extra = {}
    if closed is not None:
        out, kind, on_error = closed
        meta["closed_loop"] = {"method": kind, "on_error": on_error, "detect_force_n": DETECT_FORCE_N,
                               "detect_window_s": [DETECT_ARM_S, DETECT_DISARM_S]}
        extra = {"decisions": out.decisions.astype(np.int32), "executed": out.executed.astype(np.int32),
                 "peak_force": _peak_force(out.force_xy, bounds, n[:, 0], out.decisions),
                 "detected": out.detected.astype(np.int32)}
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
    steps found wrong), ``false_alarms`` (of those, steps that were right), ``detect_delay_s``
    (per detection: seconds after the boundary), ``peak_force_correct`` /
    ``peak_force_error`` (N: medians of the per-step peak after correct and after wrong
    decisions, STOP included).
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
    return {"reached": counts["transitions"] - counts["not_reached"], "never_reached": counts["not_reached"],
            "success": counts["success"], "stop": counts["stop"], "mistake": counts["mistake"],
            "dances": ds.n_rollouts, "completed": completed, "detected": int(det.sum()),
            "false_alarms": int(false_alarms.sum()), "detect_delay_s": delay.tolist(),
            "peak_force_correct": med(ds.peak_force[ok]), "peak_force_error": med(ds.peak_force[reached & ~ok])}
