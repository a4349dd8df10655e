"""Batched dance rollouts: ``jit(vmap(scan(step)))`` over worlds in MJX, or plain MuJoCo.

One world = one dance (subject x step sequence x trial). Its trial parameters are batched
data; the model is static. Each physics step (1 kHz):

1. the leader's hand rest pose at ``t`` (``human.hand_target``) and the robot's reference
   velocity (``human.reference_pose``, differentiated);
2. the coupling wrench from the robot's state -> ``xfrc_applied`` of the upper body;
3. the Motion Generator's velocity command from the last F/T reading -> ``ctrl``;
4. ``forward -> sensor_acc -> euler``: with no constraint rows MJX's ``forward`` returns before
   the acceleration-stage sensors, so ``sensor_acc`` is called explicitly (the F/T sensor
   would otherwise read 0).

F/T is recorded as the mean over blocks of ``decimate`` physics steps (``decimate = 1``:
raw 1 kHz). Sensor noise (white, per 1 kHz sample) is added after the scan, scaled by
``1/sqrt(decimate)`` as averaging would. Worlds run in chunks of ``chunk_size`` (memory stays
bounded, one compile for all chunks); a progress bar shows the chunks.
"""

from __future__ import annotations

from functools import partial
from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from danceestim.data import Dataset
from danceestim.knowledge import check_sequence, follower_pose
from sim import controller, human
from sim.model import ids, mj_model, mjx_model

__all__ = ["simulate", "plan_worlds", "run_worlds"]

TAIL_S = 0.5  # seconds simulated after the last step ends
BUCKET_S = 2.0  # padded dance length is rounded up to a multiple of this (fewer compiles)
UPPER_COM_Z = 1.25  # m: the upper body's centre of mass height (on the base axis)


def _targets(tp: human.TrialParams, t):
    hand_pose, hand_vel = human.hand_target(tp, t)
    ref_pose, ref_vel = jax.jvp(lambda tt: human.reference_pose(tp, tt), (t,), (jnp.ones_like(t),))
    return hand_pose, hand_vel, ref_pose, ref_vel


_targets_over_time = jax.jit(jax.vmap(_targets, in_axes=(None, 0)))


def _control(xp, hand_pose, hand_vel, ref_pose, ref_vel, qpos, qvel, sensor, stiffness, damping):
    com = xp.stack([qpos[0], qpos[1], UPPER_COM_Z + 0.0 * qpos[0]])
    wrench = controller.coupling_wrench(xp, hand_pose, hand_vel, qpos[:3], qvel[:3], stiffness, damping, com)
    ctrl = controller.motion_generator(xp, ref_pose, ref_vel, sensor, qpos[:3])
    return wrench, ctrl


def _mjx_step(m, d):
    """``forward -> sensor_acc -> euler``. MJX's own code relies on implicit rank promotion,
    so it is traced with it allowed (our code around it is checked with it raised)."""
    from mujoco import mjx

    with jax.numpy_rank_promotion("allow"):
        return mjx.euler(m, mjx.sensor_acc(m, mjx.forward(m, d)))


def _mjx_init(m, qpos3):
    from mujoco import mjx

    with jax.numpy_rank_promotion("allow"):
        d = mjx.make_data(m)
        d = d.replace(qpos=d.qpos.at[:3].set(qpos3))
        return mjx.sensor_acc(m, mjx.forward(m, d))


def _rollout_one(m, tp: human.TrialParams, noise_key, *, n_blocks: int, decimate: int):
    upper = ids()["upper"]
    dt = m.opt.timestep
    d = _mjx_init(m, follower_pose(tp.start_poses[0]))

    def phys(carry, i):
        d, filt = carry
        t = i.astype(jnp.float32) * dt
        hp, hv, rp, rv = _targets(tp, t)
        filt = controller.filter_sensor(filt, d.sensordata[:6], dt)
        wrench, ctrl = _control(jnp, hp, hv, rp, rv, d.qpos, d.qvel, filt, tp.stiffness, tp.damping)
        d = _mjx_step(m, d.replace(xfrc_applied=d.xfrc_applied.at[upper].set(wrench), ctrl=ctrl))
        return (d, filt), d.sensordata[:6]

    def block(carry, b):
        carry, s = lax.scan(phys, carry, b * decimate + jnp.arange(decimate))
        return carry, jnp.mean(s, axis=0)

    _, out = lax.scan(block, (d, d.sensordata[:6]), jnp.arange(n_blocks))
    noise = jax.random.normal(noise_key, out.shape, out.dtype) * tp.sensor_noise / jnp.sqrt(float(decimate))
    return out + noise


@partial(jax.jit, static_argnames=("n_blocks", "decimate"))
def _rollout_batch(m, tps, keys, n_blocks, decimate):
    """``m``: the MJX model, passed as data (made outside any trace), shared by all worlds."""
    return jax.vmap(partial(_rollout_one, n_blocks=n_blocks, decimate=decimate), in_axes=(None, 0, 0))(m, tps, keys)


LOCAL_BATCH = 128  # worlds per vmapped group inside a device (lax.map): keeps the state in cache


def _sharded_runner(n_blocks: int, decimate: int):
    """``shard_map`` over the host's devices (``--xla_force_host_platform_device_count``)."""
    from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

    mesh = Mesh(np.array(jax.devices()), ("w",))
    one = partial(_rollout_one, n_blocks=n_blocks, decimate=decimate)

    def local(m, tps, keys):
        return lax.map(lambda a: one(m, a[0], a[1]), (tps, keys), batch_size=LOCAL_BATCH)

    fn = jax.jit(jax.shard_map(local, mesh=mesh, in_specs=(P(), P("w"), P("w")), out_specs=P("w"), check_vma=False))
    rep, part = NamedSharding(mesh, P()), NamedSharding(mesh, P("w"))
    return lambda m, tps, keys: fn(jax.device_put(m, rep), jax.device_put(tps, part), jax.device_put(keys, part))


_RUNNERS: dict = {}


def run_worlds(tps, keys, n_blocks: int, decimate: int):
    """F/T of a batch of worlds ``[W, n_blocks, 6]`` on every host device available.

    With several CPU devices (set ``XLA_FLAGS=--xla_force_host_platform_device_count=N``
    before JAX starts; the CLI does) the worlds are split over them with ``shard_map``;
    otherwise one ``jit(vmap)``.
    """
    m = mjx_model()
    n_dev = jax.local_device_count()
    w = jax.tree.leaves(tps)[0].shape[0]
    if n_dev > 1 and w % n_dev == 0:
        key = (n_blocks, decimate, n_dev)
        if key not in _RUNNERS:
            _RUNNERS[key] = _sharded_runner(n_blocks, decimate)
        return _RUNNERS[key](m, tps, keys)
    return _rollout_batch(m, tps, keys, n_blocks, decimate)


def _rollout_native(tp: human.TrialParams, noise_key, *, n_blocks: int, decimate: int) -> np.ndarray:
    """The same rollout on plain MuJoCo (float64), one ``mj_step`` at a time."""
    import mujoco

    model = mj_model()
    data = mujoco.MjData(model)
    upper = ids(model)["upper"]
    n = n_blocks * decimate
    ts = jnp.arange(n, dtype=jnp.float32) * model.opt.timestep
    hp, hv, rp, rv = (np.asarray(a, np.float64) for a in _targets_over_time(tp, ts))
    data.qpos[:3] = np.asarray(follower_pose(tp.start_poses[0]), np.float64)
    mujoco.mj_forward(model, data)
    k, c = float(tp.stiffness), float(tp.damping)
    out = np.zeros((n, 6))
    filt = data.sensordata[:6].copy()
    dt = model.opt.timestep
    for i in range(n):
        filt = controller.filter_sensor(filt, data.sensordata[:6], dt)
        wrench, ctrl = _control(np, hp[i], hv[i], rp[i], rv[i], data.qpos, data.qvel, filt, k, c)
        data.xfrc_applied[upper] = wrench
        data.ctrl[:] = ctrl
        mujoco.mj_step(model, data)
        out[i] = data.sensordata[:6]
    out = out.reshape(n_blocks, decimate, 6).mean(1)
    noise = np.asarray(jax.random.normal(noise_key, out.shape, jnp.float32)) * float(tp.sensor_noise) / np.sqrt(decimate)
    return out + noise


def _resolve_subjects(subjects) -> list[human.Subject]:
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


def _resolve_sequences(sequences) -> list[tuple[int, ...]]:
    if isinstance(sequences, Mapping):
        sequences = list(sequences.values())
    seqs = [tuple(int(s) for s in check_sequence(seq)) for seq in sequences]
    if not seqs:
        raise ValueError("no step sequences given")
    return seqs


def plan_worlds(subjects, sequences, n_trials, key):
    """Trial parameters of every world (subject-major, then sequence, then trial)."""
    subs = _resolve_subjects(subjects)
    seqs = _resolve_sequences(sequences)
    if int(n_trials) != n_trials or n_trials < 1:
        raise ValueError(f"n_trials must be a positive integer, got {n_trials}")
    k_max = max(len(s) for s in seqs)
    tps, noise_keys, meta = [], [], []
    for i, s in enumerate(subs):
        for j, seq in enumerate(seqs):
            for tr in range(int(n_trials)):
                wk = jax.random.fold_in(jax.random.fold_in(jax.random.fold_in(key, i), j), tr)
                k_trial, k_noise = jax.random.split(wk)
                tps.append(human.draw_trial(k_trial, s, seq, k_max))
                noise_keys.append(k_noise)
                meta.append((i, j, tr, len(seq)))
    return subs, seqs, tps, noise_keys, meta


def simulate(subjects, sequences, n_trials: int, *, key, backend: str = "mjx", decimate: int = 10,
             chunk_size: int = 256, progress: bool | None = None) -> Dataset:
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
        A :class:`danceestim.data.Dataset`.
    """
    if backend not in ("mjx", "native"):
        raise ValueError(f"backend must be 'mjx' or 'native', got {backend!r}")
    if int(decimate) != decimate or decimate < 1:
        raise ValueError(f"decimate must be a positive integer, got {decimate}")
    if int(chunk_size) != chunk_size or chunk_size < 1:
        raise ValueError(f"chunk_size must be a positive integer, got {chunk_size}")
    subs, seqs, tps, noise_keys, meta = plan_worlds(subjects, sequences, n_trials, key)
    dt = float(mj_model().opt.timestep)
    rate = 1.0 / (dt * decimate)
    ends = np.array([float(tp.start_times[-1]) for tp in tps])
    total_s = BUCKET_S * np.ceil((ends.max() + TAIL_S) / BUCKET_S)
    n_blocks = int(round(total_s * rate))
    r = len(tps)
    forces = np.zeros((r, n_blocks, 6), np.float32)
    chunks = [range(a, min(a + chunk_size, r)) for a in range(0, r, chunk_size)] if backend == "mjx" else [range(i, i + 1) for i in range(r)]
    show = (len(chunks) > 1) if progress is None else progress
    from tqdm.auto import tqdm

    bar = tqdm(total=r, desc=f"simulate ({backend})", unit="dance", disable=not show)
    for ch in chunks:
        idx = list(ch)
        if backend == "mjx":
            width = min(chunk_size, r)
            width += (-width) % jax.local_device_count()  # split evenly over host devices
            pad = idx + [idx[-1]] * (width - len(idx))
            batch = jax.tree.map(lambda *x: jnp.stack(x), *[tps[i] for i in pad])
            keys = jnp.stack([noise_keys[i] for i in pad])
            out = np.asarray(run_worlds(batch, keys, n_blocks, int(decimate)))
            forces[idx] = out[: len(idx)]
        else:
            forces[idx[0]] = _rollout_native(tps[idx[0]], noise_keys[idx[0]], n_blocks=n_blocks, decimate=int(decimate))
        bar.update(len(idx))
    bar.close()
    k_max = max(len(s) for s in seqs)
    steps = -np.ones((r, k_max), np.int32)
    bounds = -np.ones((r, k_max + 1), np.int32)
    n_samples = np.zeros(r, np.int32)
    for w, (i, j, tr, n) in enumerate(meta):
        steps[w, :n] = seqs[j]
        bounds[w, : n + 1] = np.round(np.asarray(tps[w].start_times[: n + 1]) * rate).astype(np.int32)
        n_samples[w] = min(n_blocks, int(bounds[w, n] + round(TAIL_S * rate)))
    key_data = np.asarray(jax.random.key_data(key)).ravel().tolist() if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else np.asarray(key).ravel().tolist()
    return Dataset(
        forces=forces, n_samples=n_samples, steps=steps, boundaries=bounds,
        subject=np.array([m_[0] for m_ in meta], np.int32), trial=np.array([m_[2] for m_ in meta], np.int32),
        rate_hz=rate, subject_names=tuple(s.name for s in subs), seed=int(key_data[-1]),
        meta={"backend": backend, "decimate": int(decimate), "sequence": [m_[1] for m_ in meta],
              "sequences": [list(s) for s in seqs], "key": key_data,
              "subjects": {s.name: {f: getattr(s, f) for f in human._FIELDS} for s in subs}},
    )
