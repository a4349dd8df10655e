"""Online CAST: the streaming estimator equals the offline one; the export round trip."""

import dataclasses
import struct
import subprocess
import sys
import textwrap
import zipfile

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import HMM_OPTIONS, NN_OPTIONS
from test_estimator import canonical_datasets

from danceestim import STOP, online
from danceestim.baselines import NeuralNetwork
from danceestim.errors import FormatError
from danceestim.estimator import EstimatorConfig, StepEstimator


@pytest.fixture(scope="module")
def fitted():
    train, test = canonical_datasets(7, noise=12.0, test_noise=20.0)  # noisy: margins of a few nats
    cfg = EstimatorConfig(**HMM_OPTIONS)
    pooled = StepEstimator(cfg).fit(train)
    per_subject = StepEstimator(cfg).fit(train, by_subject=True)
    nn = NeuralNetwork(**NN_OPTIONS).fit(train)
    return pooled, per_subject, nn, test


def _stream_decisions(on, test, table, **kw):
    out = []
    for r, b, p in zip(table.rollout, table.boundary, table.prev):
        on.reset()
        on.push(test.forces[r, :b])
        out.append(on.decide(int(p), **kw))
    return np.asarray(out)


@pytest.mark.slow
def test_online_equals_offline_hmm_and_nn(fitted):
    pooled, _, nn, test = fitted
    table = test.transitions()
    offline = pooled.predict(test)
    np.testing.assert_array_equal(_stream_decisions(pooled.online(test.rate_hz), test, table), offline)
    np.testing.assert_array_equal(_stream_decisions(nn.online(test.rate_hz), test, table), nn.predict(test))


@pytest.mark.slow
def test_online_kappa_and_l_are_data(fitted):
    """Other kappa and L through the same compiled executable: still the offline decisions."""
    pooled, _, _, test = fitted
    table = test.transitions()
    on = pooled.online(test.rate_hz)
    lp = np.sort(pooled.reference_log_probs(table.prev, pooled.windows(test, table), n_last=3), axis=-1)
    median_margin = float(np.median(lp[:, -1] - lp[:, -2]))  # this kappa makes about half a STOP
    seen = []
    for kappa, n_last in [(1.0, 1), (1.3, 6), (float(np.exp(median_margin)), 3)]:
        want = pooled.predict(test, kappa=kappa, n_last=n_last)
        np.testing.assert_array_equal(_stream_decisions(on, test, table, kappa=kappa, n_last=n_last), want)
        seen.append(want)
    seen = np.concatenate(seen)
    assert np.any(seen == int(STOP)) and np.any(seen != int(STOP))  # both kinds of answer were compared


@pytest.mark.slow
def test_online_per_subject_and_lag(fitted):
    """Per-subject models are picked by subject; a negative offset becomes a lag."""
    _, per_subject, _, test = fitted
    table = test.transitions()
    offline = per_subject.predict(test)
    for sub in (0, 1):
        sel = table.subject == sub
        got = _stream_decisions(per_subject.online(test.rate_hz, subject=sub), test, table.select(sel))
        np.testing.assert_array_equal(got, offline[sel])
    cfg = dataclasses.replace(per_subject.config, offset=-0.1)
    lagged = StepEstimator.from_state(dataclasses.replace(per_subject.state, config=cfg))
    on = lagged.online(test.rate_hz, subject=1)
    assert on.spec.lag == 10
    sel = table.subject == 1
    np.testing.assert_array_equal(_stream_decisions(on, test, table.select(sel)), lagged.predict(test)[sel])


@pytest.mark.slow
def test_pure_core_in_a_scan_vmapped_over_dances(fitted):
    """The pure core pushes every sample inside one ``lax.scan`` (vmapped over dances) and
    decides at each boundary: the offline decisions, for the HMM and the NN."""
    pooled, _, nn, test = fitted
    table = test.transitions()
    for method in (pooled, nn):
        core = method.online_core(test.rate_hz)
        bounds = jnp.asarray(test.boundaries)  # [R, K+1]
        steps = jnp.asarray(test.steps)

        def dance(forces, bnd, stp):
            def body(carry, inputs):
                stream, k = carry
                x, t = inputs
                stream = online.push(core.spec, stream, x)
                at = ((t + 1 == bnd[k + 1]) & (k + 1 < bnd.shape[0] - 1)
                      & (stp[jnp.minimum(k + 1, stp.shape[0] - 1)] >= 0))
                dec = online.core_decide(core, stream, stp[k])
                return (stream, jnp.where(t + 1 == bnd[k + 1], k + 1, k)), jnp.where(at, dec, -9)

            _, decs = jax.lax.scan(body, (core.init_stream(), jnp.zeros((), jnp.int32)),
                                   (forces, jnp.arange(forces.shape[0])))
            return decs

        decs = np.asarray(jax.jit(jax.vmap(dance))(jnp.asarray(test.forces), bounds, steps))  # [R, F]
        got = np.asarray([decs[r, b - 1] for r, b in zip(table.rollout, table.boundary)])
        np.testing.assert_array_equal(got, method.predict(test))


@pytest.mark.slow
def test_export_round_trip_without_danceestim(fitted, tmp_path):
    pooled, _, nn, test = fitted
    table = test.transitions()
    path = tmp_path / "decider.npz"
    on = pooled.online(test.rate_hz)
    on.export(path)
    dec = online.load_decider(path)
    got = []
    for r, b, p in zip(table.rollout, table.boundary, table.prev):
        got.append(dec(int(p), test.forces[r, b - dec.header["length"]: b]))
    np.testing.assert_array_equal(got, pooled.predict(test))
    assert dec(int(table.prev[0]), test.forces[0, :dec.header["length"]], kappa=1.0, n_last=1) in range(-1, 5)
    # A controller with only jax and numpy (danceestim cannot be imported there).
    r, b, p = int(table.rollout[3]), int(table.boundary[3]), int(table.prev[3])
    np.save(tmp_path / "samples.npy", test.forces[r, b - dec.header["length"]: b])
    script = textwrap.dedent(f"""
        import sys; sys.modules["danceestim"] = None
        import json, numpy as np, jax
        z = np.load({str(path)!r})
        h = json.loads(str(z["header"]))
        f = jax.export.deserialize(bytearray(z["exported"].tobytes()))
        x = np.load({str(tmp_path / "samples.npy")!r}).astype(h["dtype"])
        print(int(f.call(np.int32({p}), x, np.float32(np.log(h["kappa"])), np.int32(h["n_last"]))))
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert int(out.stdout.strip()) == int(pooled.predict(test)[3])
    nn.online(test.rate_hz).export(tmp_path / "nn.npz")
    assert online.load_decider(tmp_path / "nn.npz").header["method"] == "nn"


def test_online_bad_inputs(fitted, tmp_path, user_errors):
    pooled, per_subject, nn, test = fitted
    on = pooled.online(test.rate_hz)
    with pytest.raises(ValueError, match="too short a stream"):
        on.decide(0)
    with pytest.raises(ValueError, match="shape"):
        on.push(np.zeros((3, 5), np.float32))
    with pytest.raises(ValueError, match="NaN"):
        on.push(np.full(6, np.nan, np.float32))
    with pytest.raises(TypeError, match="float"):
        on.push(np.zeros(6, np.int64))
    on.push(test.forces[0, :200])
    with pytest.raises(ValueError, match="unknown previous step"):
        on.decide(7)
    with pytest.raises(ValueError, match="kappa"):
        on.decide(0, kappa=0.5)
    with pytest.raises(ValueError, match="L must"):
        on.decide(0, n_last=99)
    with pytest.raises(ValueError, match="look ahead"):
        online.online_spec(dataclasses.replace(pooled.config, offset=0.1), 100.0)
    with pytest.raises(ValueError, match="per subject"):
        per_subject.online(test.rate_hz)
    with pytest.raises(ValueError, match="no models for subject"):
        per_subject.online(test.rate_hz, subject=9)
    with pytest.raises(ValueError, match="not fitted|fit"):
        StepEstimator().online(100.0)
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a decider")
    with pytest.raises(FormatError):
        online.load_decider(bad)
    with pytest.raises(FileNotFoundError):
        online.load_decider(tmp_path / "missing.npz")


def _rewrite_decider(src, dst, *, header=None, program=None, sign=True):
    """A copy of a decider file with its header fields or program replaced; ``sign``: with a
    digest that matches the new content (as a foreign tool would write it)."""
    import json

    with np.load(src) as z:
        h, blob = json.loads(str(z["header"])), z["exported"]
    h.update(header or {})
    blob = blob if program is None else program
    if sign:
        h["sha256"] = online._decider_digest(h, blob.tobytes())
    np.savez(dst, header=np.asarray(json.dumps(h)), exported=blob)


def test_decider_file_is_exactly_what_was_exported_or_refused(fitted, tmp_path, user_errors):
    pooled, _, nn, test = fitted
    table = test.transitions()
    path, other = tmp_path / "hmm.npz", tmp_path / "nn.npz"
    pooled.online(test.rate_hz).export(path)
    nn.online(test.rate_hz).export(other)
    dec = online.load_decider(path)
    r, b, p = int(table.rollout[0]), int(table.boundary[0]), int(table.prev[0])
    x = test.forces[r, b - dec.header["length"]: b]
    want = dec(p, x)
    raw = path.read_bytes()
    # the bytes the decider is made of: each zip member's data (the .npy header and array)
    with zipfile.ZipFile(path) as zf:
        members = []
        for info in zf.infolist():
            name_len, extra_len = struct.unpack("<HH", raw[info.header_offset + 26: info.header_offset + 30])
            start = info.header_offset + 30 + name_len + extra_len
            members.append(range(start, start + info.compress_size))
    # one flipped bit (every 97th byte) in a member's data is always refused; one in the zip's own
    # bookkeeping (versions, timestamps, attributes, extra fields: records the reader skips) is
    # refused or loads the identical decider
    flipped_data = 0
    for pos in range(0, len(raw), 97):
        flipped = bytearray(raw)
        flipped[pos] ^= 0x01
        (tmp_path / "flip.npz").write_bytes(bytes(flipped))
        in_data = any(pos in m for m in members)
        flipped_data += in_data
        try:
            same = online.load_decider(tmp_path / "flip.npz")
        except FormatError as exc:
            assert "flip.npz" in str(exc)
            continue
        assert not in_data, f"a flipped bit at byte {pos} of the decider's data loaded"
        assert same.header == dec.header and same._exp.mlir_module_serialized == dec._exp.mlir_module_serialized
    assert flipped_data > 0.9 * len(range(0, len(raw), 97))
    with np.load(other) as z:  # another decider's program under this header: the digest differs
        _rewrite_decider(path, tmp_path / "swap.npz", program=z["exported"], sign=False)
    with pytest.raises(FormatError, match="digest"):
        online.load_decider(tmp_path / "swap.npz")
    # a header edited and re-signed is validated like any other file's
    for edit, match in [({"n_states": 0}, "n_states"), ({"n_last": 9}, "L must"), ({"kappa": 0.1}, "kappa"),
                        ({"length": 7}, "length"), ({"dtype": "int8"}, "dtype"), ({"steps": ["A"]}, "step names"),
                        ({"method": "svm"}, "method"), ({"n_features": 5}, "takes")]:
        _rewrite_decider(path, tmp_path / "edit.npz", header=edit)
        with pytest.raises(FormatError, match=match):
            online.load_decider(tmp_path / "edit.npz")
    (tmp_path / "short.npz").write_bytes(raw[: len(raw) // 2])
    for bad in (tmp_path / "short.npz", tmp_path, tmp_path / "empty.npz"):
        if bad.name == "empty.npz":
            bad.write_bytes(b"")
        with pytest.raises(FormatError):
            online.load_decider(bad)
    assert online.load_decider(path)(p, x) == want  # the exported file itself still loads
    with pytest.raises(IsADirectoryError, match="it is a directory"):
        online.export_decider(nn.online_core(test.rate_hz), tmp_path)
    with pytest.raises(OSError, match="cannot write /proc/self/d.npz"):
        online.export_decider(nn.online_core(test.rate_hz), "/proc/self/d.npz")
    for prev in (99, -1, 1.5, True, None):
        with pytest.raises(ValueError, match="unknown previous step"):
            dec(prev, x)
    with pytest.raises(ValueError, match="float32 scores reliably"):
        dec(p, np.full_like(x, 1e30))
    with pytest.raises(ValueError, match="NaN"):
        dec(p, np.full_like(x, np.nan))
    with pytest.raises(TypeError, match="samples must be an array"):
        dec(p, [[0.0] * 6, [0.0] * 5])
