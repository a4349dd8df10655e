"""Property-based bad input for files, datasets, the feature extractor, the baselines and the
metrics. The engine and the Step Estimator's own arguments are in ``test_bad_inputs.py``.

Every generated bad input must end in a ``ValueError``/``TypeError`` (a ``FormatError`` for a
file) raised by our own code, whose message names the argument (or the file) -- never a raw
numpy/JAX/zipfile/json error, a NaN result or a silent truncation.
"""

import dataclasses
import io
import json
import pickle
import uuid
import zipfile

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from test_estimator import synthetic_dataset

from danceestim import Step, successors
from danceestim.baselines import NeuralNetwork, NNConfig, ThresholdRules
from danceestim.data import FORMAT_VERSION, Dataset, FormatError, MissingFileError, Transitions, load_npz, save_npz
from danceestim.estimator import StepEstimator
from danceestim.features import extract_instant, extract_windows, segment_edges, windows_for
from danceestim.metrics import confusion, outcomes, summarize

pytestmark = pytest.mark.usefixtures("user_errors")  # the errors users see (conftest)

SET = settings(max_examples=30, deadline=None)
FEW = settings(max_examples=15, deadline=None)

BASE = synthetic_dataset(np.random.default_rng(0), n_trials=1)  # 4 dances, 1 subject
R, S = BASE.forces.shape[:2]
K = BASE.steps.shape[1]


def _raises_naming(fn, names, types=(ValueError, TypeError)):
    """``fn()`` raises one of ``types`` from our code, naming one of ``names``."""
    with pytest.raises(types) as info:
        fn()
    msg = str(info.value)
    names = (names,) if isinstance(names, str) else names
    assert any(n in msg for n in names), f"message does not name {names}: {msg!r}"
    tb = info.traceback[-1]
    assert "danceestim" in str(tb.path), f"raised from {tb.path}: {msg}"
    return info.value


# ----------------------------------------------------------------------------- Dataset fields

@SET
@given(st.integers(0, R - 1), st.integers(0, S - 1), st.integers(0, 5), st.sampled_from([np.nan, np.inf, -np.inf]))
def test_dataset_non_finite_forces_name_the_dance(r, s, c, value):
    f = BASE.forces.copy()
    f[r, s, c] = value
    err = _raises_naming(lambda: dataclasses.replace(BASE, forces=f), "forces", ValueError)
    assert f"dance {r}" in str(err)


@SET
@given(st.sampled_from([np.complex64, np.complex128, np.float16, np.int32, np.int64, np.bool_, object, "U3"]))
def test_dataset_forces_of_the_wrong_dtype(dtype):
    f = BASE.forces.astype(dtype) if dtype != "U3" else np.full(BASE.forces.shape, "x")
    _raises_naming(lambda: dataclasses.replace(BASE, forces=f), "forces", TypeError)


INT_FIELDS = ("n_samples", "steps", "boundaries", "subject", "trial")


@SET
@given(st.sampled_from(INT_FIELDS), st.sampled_from(["float_integral", "float_fraction", "bool", "complex", "str"]))
def test_dataset_integer_fields_need_integer_dtypes(field, how):
    a = np.asarray(getattr(BASE, field))
    bad = {
        "float_integral": a.astype(np.float64),
        "float_fraction": a + 0.5,
        "bool": a.astype(bool),
        "complex": a.astype(np.complex128),
        "str": a.astype(str),
    }[how]
    _raises_naming(lambda: dataclasses.replace(BASE, **{field: bad}), field, TypeError)


@SET
@given(st.integers(0, R - 1), st.one_of(st.integers(-10**6, -1), st.integers(1, 10**6)))
def test_dataset_subject_ids_out_of_range(r, sid):
    sub = BASE.subject.copy()
    sub[r] = sid  # one subject name: only 0 is valid
    _raises_naming(lambda: dataclasses.replace(BASE, subject=sub), "subject", ValueError)


@SET
@given(st.sampled_from([(), ("S0", "S0"), ("S0", ""), ("S0", 3), "S0", None, 3, ("S0", None)]))
def test_dataset_bad_subject_names(names):
    _raises_naming(lambda: dataclasses.replace(BASE, subject_names=names), "subject_names")


@SET
@given(st.one_of(
    st.sampled_from([0, 0.0, -1.0, float("nan"), float("inf"), -float("inf"), True, False, "100", None, 1j, [100.0]]),
    st.floats(max_value=0.0, allow_nan=False),
))
def test_dataset_bad_rate(rate):
    _raises_naming(lambda: dataclasses.replace(BASE, rate_hz=rate), "rate_hz")


@SET
@given(st.one_of(st.floats(allow_nan=True), st.sampled_from(["0", None, True, [1], np.float64(2.0)])))
def test_dataset_bad_seed(seed):
    _raises_naming(lambda: dataclasses.replace(BASE, seed=seed), "seed", TypeError)


@SET
@given(st.sampled_from([[1, 2], "meta", None, {"x": object()}, {"x": {1, 2}}, {"x": np.zeros(3)}, {"x": b"raw"}]))
def test_dataset_meta_must_be_a_json_dict(meta):
    _raises_naming(lambda: dataclasses.replace(BASE, meta=meta), "meta", TypeError)


@SET
@given(st.integers(0, R - 1), st.one_of(st.integers(-10**6, -1), st.integers(S + 1, S + 10**6)))
def test_dataset_n_samples_out_of_range(r, n):
    ns = BASE.n_samples.copy()
    ns[r] = n
    _raises_naming(lambda: dataclasses.replace(BASE, n_samples=ns), "n_samples", ValueError)


@SET
@given(st.integers(0, R - 1), st.integers(0, K - 1), st.sampled_from(["value", "gap", "rule", "short"]), st.data())
def test_dataset_bad_steps(r, k, how, data):
    steps = BASE.steps.copy()
    n = int((steps[r] >= 0).sum())
    if how == "value":
        steps[r, k] = data.draw(st.one_of(st.integers(-100, -2), st.integers(5, 100)))
    elif how == "gap":
        steps[r, min(k, n - 2)] = -1  # padding before the last step
    elif how == "rule":
        steps[r, 1] = next(x for x in Step if x not in successors(int(steps[r, 0])))
    else:
        steps[r, 1:] = -1
    _raises_naming(lambda: dataclasses.replace(BASE, steps=steps), "steps", ValueError)


@SET
@given(st.integers(0, R - 1), st.data())
def test_dataset_bad_boundaries(r, data):
    b = BASE.boundaries.copy()
    n = int((BASE.steps[r] >= 0).sum())
    j = data.draw(st.integers(0, n))
    neighbour = b[r, j - 1] if j else b[r, 1]  # equal to a neighbour: not increasing
    b[r, j] = data.draw(st.sampled_from([-5, int(BASE.n_samples[r]) + 1, int(neighbour)]))
    _raises_naming(lambda: dataclasses.replace(BASE, boundaries=b), "boundaries", ValueError)


@SET
@given(st.sampled_from(INT_FIELDS + ("forces",)), st.integers(1, 3))
def test_dataset_wrong_shapes(field, extra):
    a = np.asarray(getattr(BASE, field))
    bad = np.concatenate([a] + [a[:1]] * extra) if field != "forces" else a[..., :extra]
    _raises_naming(lambda: dataclasses.replace(BASE, **{field: bad}), field, ValueError)


def test_dataset_valid_variants_still_work():
    # lists, float64 forces, an empty selection
    ds = Dataset(forces=BASE.forces.astype(np.float64), n_samples=list(BASE.n_samples), steps=BASE.steps.tolist(),
                 boundaries=BASE.boundaries, subject=BASE.subject, trial=BASE.trial, rate_hz=np.float32(100),
                 subject_names=["S0"], seed=np.int64(3))
    assert ds.subject_names == ("S0",) and isinstance(ds.rate_hz, float) and ds.seed == 3
    assert len(ds.transitions()) == len(BASE.transitions())
    assert ds.select(np.zeros(R, bool)).n_rollouts == 0


# ----------------------------------------------------------------------------- files

@pytest.fixture(scope="module")
def files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("files")
    ds_path, est_path = folder / "data.npz", folder / "est.npz"
    BASE.save(ds_path)
    est = StepEstimator(n_segments=5, n_mix=1, t_effective=0.5).fit(
        synthetic_dataset(np.random.default_rng(0), n_trials=3))
    est.save(est_path)
    return _Files((folder, {"dataset": ds_path.read_bytes(), "estimator": est_path.read_bytes()}))


class _Files(tuple):
    """(folder, {kind: bytes of a valid file}) with a short repr for hypothesis' reports."""

    def __repr__(self):
        return "<valid dataset and estimator files>"


LOADERS = {"dataset": Dataset.load, "estimator": StepEstimator.load}


def _write(folder, data: bytes):
    p = folder / f"{uuid.uuid4().hex}.npz"
    p.write_bytes(data)
    return p


def _members(data: bytes) -> dict:
    with zipfile.ZipFile(io.BytesIO(data)) as zf:
        return {i.filename: zf.read(i) for i in zf.infolist()}


def _zip(members: dict, compression=zipfile.ZIP_STORED) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression) as zf:
        for name, b in members.items():
            zf.writestr(name, b)
    return buf.getvalue()


def _npy(a) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=True)
    return buf.getvalue()


def _header(data: bytes) -> dict:
    return json.loads(str(np.load(io.BytesIO(_members(data)["header.npy"]))))


def _with_header(data: bytes, header_value=None, *, text=None) -> bytes:
    """``data`` with its header replaced by ``header_value`` as JSON (or by raw ``text``)."""
    m = _members(data)
    text = json.dumps(header_value) if text is None else text
    m["header.npy"] = _npy(np.asarray(text))
    return _zip(m)


def _load_fails(folder, kind, data, names=()):
    """Loading ``data`` as ``kind`` raises a FormatError naming the file (and ``names``)."""
    p = _write(folder, data)
    err = _raises_naming(lambda: LOADERS[kind](p), (str(p),), FormatError)
    for n in names:
        assert n in str(err), (n, str(err))
    return err


def test_valid_files_round_trip(files):
    folder, raw = files
    back = Dataset.load(_write(folder, raw["dataset"]))
    np.testing.assert_array_equal(back.forces, BASE.forces)
    assert back.subject_names == BASE.subject_names and _header(raw["dataset"])["kind"] == "dataset"
    assert StepEstimator.load(_write(folder, raw["estimator"])).params is not None


@SET
@given(st.sampled_from(sorted(LOADERS)), st.data())
def test_truncated_files(files, kind, data):
    folder, raw = files
    cut = data.draw(st.integers(0, len(raw[kind]) - 1))
    _load_fails(folder, kind, raw[kind][:cut])


@settings(max_examples=40, deadline=None)
@given(st.sampled_from(sorted(LOADERS)), st.data())
def test_flipped_bytes_load_or_fail_cleanly(files, kind, data):
    """A flipped byte either leaves a loadable file (zip fields nobody checks: timestamps,
    attributes) or gives a FormatError -- never a raw error."""
    folder, raw = files
    b = bytearray(raw[kind])
    for _ in range(data.draw(st.integers(1, 3))):
        b[data.draw(st.integers(0, len(b) - 1))] ^= data.draw(st.integers(1, 255))
    p = _write(folder, bytes(b))
    try:
        LOADERS[kind](p)
    except FormatError as err:
        assert str(p) in str(err)


@SET
@given(st.sampled_from(sorted(LOADERS)), st.binary(max_size=300), st.booleans())
def test_garbage_files(files, kind, junk, zip_prefix):
    folder, _ = files
    _load_fails(folder, kind, (b"PK\x03\x04" if zip_prefix else b"") + junk)


@SET
@given(st.sampled_from(sorted(LOADERS)), st.data())
def test_dropped_members_are_named(files, kind, data):
    folder, raw = files
    m = _members(raw[kind])
    drop = data.draw(st.sampled_from(sorted(m)))
    del m[drop]
    _load_fails(folder, kind, _zip(m), names=(drop[:-4],))


JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=5),
    lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=5), c, max_size=3),
    max_leaves=8,
)


@SET
@given(st.sampled_from(sorted(LOADERS)), JSON.filter(lambda v: not isinstance(v, dict)))
def test_header_not_an_object(files, kind, value):
    folder, raw = files
    _load_fails(folder, kind, _with_header(raw[kind], value), names=("JSON object",))


@SET
@given(st.sampled_from(sorted(LOADERS)), st.text(max_size=20).filter(lambda t: not _is_json(t)))
def test_header_not_json(files, kind, text):
    folder, raw = files
    _load_fails(folder, kind, _with_header(raw[kind], text=text), names=("JSON",))


def _is_json(text):
    try:
        json.loads(text)
        return True
    except ValueError:
        return False


@SET
@given(st.sampled_from(sorted(LOADERS)),
       st.one_of(st.sampled_from(["1", 1.5, 1.0, None, True, [1], {"v": 1}, 0, 2, -1]), st.integers(2, 10**9),
                 st.text(max_size=3)))
def test_header_bad_versions(files, kind, version):
    from danceestim import data, estimator

    current = {"dataset": data.FORMAT_VERSION, "estimator": estimator.FORMAT_VERSION}[kind]
    assume(not (type(version) is int and version == current))  # that one is valid
    folder, raw = files
    h = _header(raw[kind])
    h["version"] = version
    _load_fails(folder, kind, _with_header(raw[kind], h), names=("version",))


@pytest.mark.parametrize("kind", sorted(LOADERS))
def test_header_without_version_or_text(files, kind):
    folder, raw = files
    h = _header(raw[kind])
    del h["version"]
    _load_fails(folder, kind, _with_header(raw[kind], h), names=("version",))
    m = _members(raw[kind])
    m["header.npy"] = _npy(np.arange(3))
    _load_fails(folder, kind, _zip(m), names=("header",))


@SET
@given(st.sampled_from(sorted(LOADERS)), st.sampled_from(["swap", "other", "type"]), st.data())
def test_wrong_kind_of_file(files, kind, how, data):
    folder, raw = files
    other = "estimator" if kind == "dataset" else "dataset"
    if how == "swap":  # the other kind's file as it is saved today
        _load_fails(folder, kind, raw[other])
        return
    h = _header(raw[other] if how == "other" else raw[kind])
    h["kind"] = other if how == "other" else data.draw(st.sampled_from([1, None, ["dataset"], True]))
    if h["kind"] is None:
        h["kind"] = 0
    _load_fails(folder, kind, _with_header(raw[other] if how == "other" else raw[kind], h),
                names=("kind",) if how == "type" else (other,))


@pytest.mark.parametrize("kind", sorted(LOADERS))
def test_pickled_payload_is_refused(files, kind):
    folder, raw = files
    m = _members(raw[kind])
    victim = "forces.npy" if kind == "dataset" else "means.npy"
    m[victim] = _npy(np.array([{"evil": 1}, None], dtype=object))
    err = _load_fails(folder, kind, _zip(m, zipfile.ZIP_DEFLATED), names=("pickle", "object", victim[:-4]))
    assert "allow_pickle=False" in str(err)
    # a bare pickle and a bare .npy file are not npz archives
    _load_fails(folder, kind, pickle.dumps({"version": 1}), names=("npz",))
    _load_fails(folder, kind, _npy(np.zeros(3)), names=("npz",))


@SET
@given(st.sampled_from(sorted(LOADERS)), st.data())
def test_corrupted_npy_members(files, kind, data):
    folder, raw = files
    m = _members(raw[kind])
    victim = data.draw(st.sampled_from(sorted(m)))
    b = m[victim]
    how = data.draw(st.sampled_from(["truncate", "extend", "magic"]))
    if how == "truncate":
        m[victim] = b[: data.draw(st.integers(0, len(b) - 1))]
    elif how == "extend":
        m[victim] = b + b"\0" * data.draw(st.integers(1, 16))
    else:
        m[victim] = b"XX" + b[2:]
    _load_fails(folder, kind, _zip(m), names=(victim[:-4],))


@pytest.mark.parametrize("kind", sorted(LOADERS))
def test_missing_empty_and_directory(files, kind):
    folder, _ = files
    missing = folder / "nope" / "none.npz"
    err = _raises_naming(lambda: LOADERS[kind](missing), (str(missing),), MissingFileError)
    assert isinstance(err, FileNotFoundError) and isinstance(err, FormatError)
    _load_fails(folder, kind, b"", names=("empty",))
    _raises_naming(lambda: LOADERS[kind](folder), (str(folder),), FormatError)


@SET
@given(st.sampled_from([
    ("rate_hz", "fast"), ("rate_hz", -1.0), ("rate_hz", None), ("subject_names", "S0"), ("subject_names", []),
    ("seed", 1.5), ("meta", [1]), ("meta", None),
]))
def test_dataset_header_fields_are_validated(files, field_value):
    folder, raw = files
    field, value = field_value
    h = _header(raw["dataset"])
    h[field] = value
    _load_fails(folder, "dataset", _with_header(raw["dataset"], h), names=(field,))


@SET
@given(st.sampled_from(["rate_hz", "subject_names", "seed", "meta"]))
def test_dataset_header_missing_fields(files, field):
    folder, raw = files
    h = _header(raw["dataset"])
    del h[field]
    _load_fails(folder, "dataset", _with_header(raw["dataset"], h), names=(field,))


@SET
@given(st.sampled_from(["nan_forces", "float_steps", "subject_range", "complex_forces"]))
def test_dataset_file_with_invalid_arrays(files, how):
    folder, _ = files
    arrays = dict(forces=BASE.forces.copy(), n_samples=BASE.n_samples, steps=BASE.steps, boundaries=BASE.boundaries,
                  subject=BASE.subject.copy(), trial=BASE.trial)
    field = {"nan_forces": "forces", "float_steps": "steps", "subject_range": "subject",
             "complex_forces": "forces"}[how]
    if how == "nan_forces":
        arrays["forces"][1, 3, 2] = np.nan
    elif how == "float_steps":
        arrays["steps"] = BASE.steps + 0.25
    elif how == "subject_range":
        arrays["subject"][0] = 4
    else:
        arrays["forces"] = BASE.forces.astype(np.complex64)
    p = folder / f"{uuid.uuid4().hex}.npz"
    save_npz(p, dict(version=1, rate_hz=100.0, subject_names=["S0"], seed=0, meta={}), arrays, kind="dataset")
    _raises_naming(lambda: Dataset.load(p), (field,), FormatError)


def test_load_npz_returns_dicts_that_name_missing_keys(files):
    folder, raw = files
    header, arrays = load_npz(_write(folder, raw["dataset"]), FORMAT_VERSION, "dataset")
    _raises_naming(lambda: header["nonexistent"], "nonexistent", FormatError)
    _raises_naming(lambda: arrays["nonexistent"], "nonexistent", FormatError)


def test_save_npz_refuses_bad_input(tmp_path):
    p = tmp_path / "x.npz"
    _raises_naming(lambda: save_npz(p, {"version": 1, "x": object()}, {}), "header", TypeError)
    _raises_naming(lambda: save_npz(p, {"version": 1}, {"a": np.array([None], object)}), "a", TypeError)
    _raises_naming(lambda: save_npz(p, {"version": 1}, {}, kind="model"), "kind", ValueError)
    assert not p.exists()


# ----------------------------------------------------------------------------- features

FORCES = np.random.default_rng(5).normal(size=(3, 200, 6)).astype(np.float32)
NS = np.array([200, 200, 200])
GEOM = dict(t_effective=0.3, n_segments=3, rate_hz=100.0)


def _windows(**kw):
    args = dict(forces=FORCES, n_samples=NS, rollout=np.array([0, 2]), boundary=np.array([100, 150]), **GEOM)
    args.update(kw)
    return extract_windows(args.pop("forces"), args.pop("n_samples"), args.pop("rollout"), args.pop("boundary"), **args)


@SET
@given(st.floats(0, 190).filter(lambda x: x != int(x)))
def test_fractional_boundary_is_an_error_not_truncated(b):
    _raises_naming(lambda: _windows(boundary=np.array([100.0, b])), "boundary", TypeError)


@SET
@given(st.sampled_from(["offset", "t_effective", "rate_hz"]),
       st.sampled_from([float("nan"), float("inf"), -float("inf"), "0.1", None, True, 1j]))
def test_non_finite_or_non_numeric_geometry(name, value):
    _raises_naming(lambda: _windows(**{name: value}), name)


@SET
@given(st.one_of(st.floats(allow_nan=True), st.sampled_from(["2", True, False, None, [2], np.float64(3.0)]),
                 st.integers(-100, 0)))
def test_bad_n_segments(n):
    _raises_naming(lambda: _windows(n_segments=n), "n_segments")
    _raises_naming(lambda: segment_edges(0.3, n, 100.0), "n_segments")


@SET
@given(st.integers(1, 6), st.integers(1, 8), st.sampled_from([np.float32, np.float64]))
def test_no_windows_give_an_empty_result(t, d, dtype):
    out = extract_windows(np.zeros((2, 100, d), dtype), np.array([100, 100]), np.array([], np.int64), [],
                          t_effective=0.5, n_segments=t, rate_hz=100.0)
    assert out.shape == (0, t, d) and out.dtype == np.float32
    table = BASE.transitions().select(np.zeros(len(BASE.transitions()), bool))
    assert windows_for(BASE, table, t_effective=0.5, n_segments=t).shape == (0, t, 6)


@SET
@given(st.sampled_from([np.complex64, np.float16, np.int32, np.bool_]))
def test_features_forces_dtype(dtype):
    _raises_naming(lambda: _windows(forces=FORCES.astype(dtype)), "forces", TypeError)


@SET
@given(st.one_of(st.integers(-10, -1), st.integers(3, 100)))
def test_rollout_out_of_range(r):
    _raises_naming(lambda: _windows(rollout=np.array([0, r])), "rollout", ValueError)


@SET
@given(st.sampled_from(["rollout", "boundary", "n_samples"]), st.sampled_from(["float", "bool", "shape"]))
def test_index_arrays(name, how):
    good = {"rollout": np.array([0, 2]), "boundary": np.array([100, 150]), "n_samples": NS}[name]
    bad = {"float": good.astype(float), "bool": good.astype(bool), "shape": np.concatenate([good, good[:1]])}[how]
    _raises_naming(lambda: _windows(**{name: bad}), name)


def test_nan_forces_in_features_name_the_dance():
    f = FORCES.copy()
    f[2, 10, 1] = np.nan
    err = _raises_naming(lambda: _windows(forces=f), "forces", ValueError)
    assert "dance 2" in str(err)


@SET
@given(st.sampled_from([0.0, -0.02, float("nan"), "0.02", True, 1e-5]))
def test_extract_instant_t_instant(t):
    _raises_naming(lambda: extract_instant(BASE, BASE.transitions(), t_instant=t), "t_instant")


def test_windows_for_checks_its_dataset_and_table():
    table = BASE.transitions()
    _raises_naming(lambda: windows_for("data", table, t_effective=0.3, n_segments=3), "dataset", TypeError)
    _raises_naming(lambda: windows_for(BASE, tuple(table), t_effective=0.3, n_segments=3), "table", TypeError)
    bad = table._replace(rollout=table.rollout + R)
    _raises_naming(lambda: windows_for(BASE, bad, t_effective=0.3, n_segments=3), "rollout", ValueError)
    bad = table._replace(prev=np.full(len(table), 9))
    _raises_naming(lambda: windows_for(BASE, bad, t_effective=0.3, n_segments=3), "prev", ValueError)


# ----------------------------------------------------------------------------- baselines

NN_BAD = {
    "widths": [(), (0,), (2.5,), ("16",), 16, "16", (True,), (-4,)],
    "learning_rates": [(), (float("nan"),), (0.0,), (-1e-3,), (float("inf"),), 1e-3, ("0.1",)],
    "epochs": [0, -1, 1.5, True, "10", None],
    "folds": [0, -1, 2.5, True, "4", None],
    "val_fraction": [0.0, 1.0, -0.1, 1.5, float("nan"), "0.2", True],
    "kappa": [0.5, 0.0, float("nan"), float("inf"), "2", True],
    "kappa_grid": [(), (0.5,), (float("nan"),), 2.0, ("1",), (1.0, float("inf"))],
    "t_instant": [0.0, -0.02, float("nan"), float("inf"), "0.02"],
    "seed": [-1, 1.5, "0", True, 2**70],
}


@settings(max_examples=40, deadline=None)
@given(st.sampled_from([(k, v) for k, vs in NN_BAD.items() for v in vs]))
def test_nn_config_is_validated_at_construction(field_value):
    field, value = field_value
    _raises_naming(lambda: NeuralNetwork(**{field: value}), field)
    _raises_naming(lambda: NeuralNetwork(dataclasses.replace(NNConfig(), **{field: value})), field)


def test_nn_unknown_option_and_config_type():
    _raises_naming(lambda: NeuralNetwork(width=3), "width", TypeError)
    _raises_naming(lambda: NeuralNetwork({"epochs": 3}), "config", TypeError)


@SET
@given(st.sampled_from([("t_instant", v) for v in (0.0, -1.0, float("nan"), "0.02", True)]
                       + [("coverage", v) for v in (0.0, 1.5, -0.5, float("nan"), "0.9", False)]))
def test_threshold_rules_options(field_value):
    field, value = field_value
    _raises_naming(lambda: ThresholdRules(**{field: value}), field)


@pytest.fixture(scope="module")
def fitted_nn():
    return NeuralNetwork(widths=(4,), learning_rates=(1e-2,), epochs=5).fit(BASE)


@SET
@given(st.sampled_from([0.5, 0.0, -2.0, float("nan"), float("inf"), "2", True, None, [2.0]]))
def test_nn_predict_kappa(fitted_nn, kappa):
    if kappa is None:
        assert fitted_nn.predict(BASE).shape == (len(BASE.transitions()),)
        return
    _raises_naming(lambda: fitted_nn.predict(BASE, kappa=kappa), "kappa")


def test_baselines_fit_and_predict_preconditions():
    _raises_naming(lambda: NeuralNetwork(folds=1, val_fraction=0.99).fit(BASE.select([0])), "too few", ValueError)
    n = len(BASE.select([0]).transitions())
    _raises_naming(lambda: NeuralNetwork(folds=n + 1).fit(BASE.select([0])), "folds", ValueError)
    _raises_naming(lambda: NeuralNetwork().fit("data"), "dataset", TypeError)
    _raises_naming(lambda: NeuralNetwork().predict(BASE), "not fitted", ValueError)
    _raises_naming(lambda: ThresholdRules().predict(BASE), "not fitted", ValueError)
    _raises_naming(lambda: ThresholdRules().fit(BASE.select([0])), "no training samples", ValueError)
    rules = ThresholdRules().fit(BASE)
    table = BASE.transitions()
    _raises_naming(lambda: rules.predict(BASE, table._replace(prev=table.prev + 7)), "prev", ValueError)
    _raises_naming(lambda: rules.predict(BASE, list(table)), "table", TypeError)


# ----------------------------------------------------------------------------- metrics

TABLE = BASE.transitions()


@SET
@given(st.lists(st.integers(-1, 4), min_size=1, max_size=20), st.data())
def test_metrics_valid_input_is_consistent(dec, data):
    truth = data.draw(st.lists(st.integers(0, 4), min_size=len(dec), max_size=len(dec)))
    o = outcomes(dec, truth)
    m = confusion(dec, truth)
    assert m.sum() == len(dec) and int(np.sum(o == 0)) == int(np.trace(m[:, :5]))


@SET
@given(st.integers(0, 30).filter(lambda n: n != len(TABLE)))
def test_summarize_length_mismatch(n):
    _raises_naming(lambda: summarize(np.zeros(n, np.int32), TABLE), "decisions", ValueError)


@SET
@given(st.sampled_from(["outcomes", "confusion"]),
       st.sampled_from(["dec_range", "truth_range", "float", "bool", "shape", "str"]), st.data())
def test_metrics_bad_decisions_and_truth(fn, how, data):
    f = {"outcomes": outcomes, "confusion": confusion}[fn]
    dec, truth = np.array([0, 1, -1, 3]), np.array([0, 1, 2, 3])
    name = "decisions"
    if how == "dec_range":
        dec[1] = data.draw(st.one_of(st.integers(-100, -2), st.integers(5, 100)))
    elif how == "truth_range":
        truth[2], name = data.draw(st.one_of(st.integers(-100, -1), st.integers(5, 100))), "truth"
    elif how == "float":
        dec = dec + 0.5
    elif how == "bool":
        dec = dec > 0
    elif how == "shape":
        truth, name = truth[:3], "shape"
    else:
        dec = ["NT"] * 4
    _raises_naming(lambda: f(dec, truth), name)


def test_summarize_checks_its_table():
    dec = TABLE.next.copy()
    _raises_naming(lambda: summarize(dec, tuple(TABLE)), "table", TypeError)
    _raises_naming(lambda: summarize(dec, TABLE._replace(next=TABLE.next + 5)), "next", ValueError)
    _raises_naming(lambda: confusion(np.zeros((2, 2), int), np.zeros((2, 2), int)), "1-dimensional", ValueError)
    assert summarize(dec, TABLE)["rate_method1"] == 100.0
    assert isinstance(TABLE, Transitions)


# ----------------------------------------------------------------------------- run seeds and result rows

def _run_configs(seed):
    from danceestim.experiments import calibrate, configs, userdata

    return {"PaperConfig": configs.PaperConfig(seed=seed), "SweepConfig": configs.SweepConfig(seed=seed),
            "SimulateConfig": userdata.SimulateConfig(seed=seed),
            "CalibrationConfig": calibrate.CalibrationConfig(seed=seed, report_seed=0 if seed else 1),
            "CalibrationConfig.report_seed": calibrate.CalibrationConfig(seed=0 if seed else 1, report_seed=seed)}


@FEW
@given(st.one_of(st.integers(max_value=-1), st.integers(min_value=2**32), st.sampled_from([2**63, 2**64, 2**70])))
def test_run_seeds_out_of_range_are_refused(seed):
    """A seed the run's key would alias (>= 2**32: its low 32 bits only) or overflow on, or a
    negative one, is a one-line ValueError of the config's own check, before any work."""
    for what, cfg in _run_configs(seed).items():
        with pytest.raises(ValueError) as info:
            cfg.validate()
        msg = str(info.value)
        assert "seed must be" in msg and str(seed) in msg and "\n" not in msg, (what, msg)
        assert "experiments" in str(info.traceback[-1].path), (what, info.traceback[-1].path)


@FEW
@given(st.integers(0, 2**32 - 1))
def test_run_seeds_in_range_are_accepted(seed):
    for cfg in _run_configs(seed).values():
        assert cfg.validate() is cfg


_ROW_FIELDS = ["subject", "kappa", "success", "rate", "fingerprint", "digest"]
_VALUES = st.one_of(st.integers(-10**6, 10**6), st.floats(allow_nan=False, allow_infinity=False),
                    st.text(st.characters(codec="utf-8", exclude_characters="\r\x00"), max_size=8), st.none())


@SET
@given(st.fixed_dictionaries({f: _VALUES for f in _ROW_FIELDS[:-1]}), st.sampled_from(_ROW_FIELDS[:-1]), _VALUES)
def test_edited_result_rows_no_longer_verify(row, field, value):
    """A row sealed with its digest verifies after a CSV round trip; any value edited (one that
    reads back as other text) does not."""
    import csv as _csv

    from danceestim.experiments import sweep

    buf = io.StringIO()
    w = _csv.DictWriter(buf, fieldnames=_ROW_FIELDS)
    w.writeheader()
    w.writerows(sweep.sealed([row], _ROW_FIELDS))
    [back] = list(_csv.DictReader(io.StringIO(buf.getvalue())))
    assert sweep._row_intact(back, _ROW_FIELDS)
    edited = dict(back, **{field: "" if value is None else str(value)})
    assume(edited[field] != back[field])
    assert not sweep._row_intact(edited, _ROW_FIELDS)
