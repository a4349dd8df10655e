"""danceestim.io: ROS bags (ROS 2 MCAP / SQLite3, ROS 1) and tables (CSV / Parquet).

The reader is checked on bags written here with rosbags' own writers (not ours), the writers
by round trips; every reader error has a test naming its message.
"""

import csv
import json
import math
import pathlib
import re
import sys

import numpy as np
import pytest

pytest.importorskip("rosbags")
pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")

from rosbags.rosbag1 import Writer as Writer1  # noqa: E402
from rosbags.rosbag2 import StoragePlugin  # noqa: E402
from rosbags.rosbag2 import Writer as Writer2  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402
from test_estimator import synthetic_dataset  # noqa: E402

from danceestim import PAPER_SEQUENCES, Step  # noqa: E402
from danceestim import io as dio  # noqa: E402
from danceestim.data import Dataset  # noqa: E402
from danceestim.errors import FormatError, MissingFileError  # noqa: E402
from danceestim.estimator import EstimatorConfig, StepEstimator  # noqa: E402

KINDS = ("mcap", "sqlite3", "ros1")
T0 = 1_700_000_000 * 10**9  # the test bags' first header stamp (ns)
WRENCH = "geometry_msgs/msg/WrenchStamped"
STRING = "std_msgs/msg/String"
SEQ = ("CCL", "NT", "CCR")  # a waltz-valid sequence (CCL->NT, NT->CCR)


# ----------------------------------------------------------------------------- reference bags
def bag_path(folder, kind, name="bag"):
    return pathlib.Path(folder) / (f"{name}.bag" if kind == "ros1" else name)


def write_test_bag(path, kind, *, stamps=None, values=None, steps=(), latency_ns=0, receive=None,
                   wrench_topic=dio.WRENCH_TOPIC, wrench_type=WRENCH, step_topic=dio.STEP_TOPIC, step_type=STRING,
                   info=None, info_topic=dio.INFO_TOPIC):
    """A bag written with rosbags' own writer: wrench ``values [n, 6]`` with header ``stamps``
    (received ``latency_ns`` later, or at ``receive``), ``steps`` = ``[(receive time ns, text)]``; ``None`` stamps
    leave the wrench topic out, ``steps=None`` the step topic; ``info`` (a JSON object) goes on ``info_topic``."""
    ros1 = kind == "ros1"
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    ser = ts.serialize_ros1 if ros1 else ts.serialize_cdr
    T = ts.types
    if ros1:
        writer = Writer1(path)
    else:
        writer = Writer2(path, version=9,
                         storage_plugin=StoragePlugin.MCAP if kind == "mcap" else StoragePlugin.SQLITE3)
    with writer:
        msgs = []
        if stamps is not None:
            c = writer.add_connection(wrench_topic, wrench_type, typestore=ts)
            got = np.asarray(stamps) + latency_ns if receive is None else receive
            for j, (ns, v) in enumerate(zip(stamps, np.asarray(values, np.float64).tolist())):
                ns = int(ns)
                if wrench_type == WRENCH:
                    stamp = T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)
                    hkw = dict(seq=j) if ros1 else {}
                    head = T["std_msgs/msg/Header"](stamp=stamp, frame_id="ft", **hkw)
                    vec = T["geometry_msgs/msg/Vector3"]
                    m = T[WRENCH](header=head, wrench=T["geometry_msgs/msg/Wrench"](
                        force=vec(x=v[0], y=v[1], z=v[2]), torque=vec(x=v[3], y=v[4], z=v[5])))
                else:
                    m = T[wrench_type](data=str(v[0]))
                msgs.append((int(got[j]), c, ser(m, wrench_type)))
        if steps is not None:
            c = writer.add_connection(step_topic, step_type, typestore=ts)
            for t, text in steps:
                m = T[STRING](data=text) if step_type == STRING else T[step_type](x=1.0, y=2.0, z=3.0)
                msgs.append((int(t), c, ser(m, step_type)))
        if info is not None:
            c = writer.add_connection(info_topic, STRING, typestore=ts)
            msgs.append((T0, c, ser(T[STRING](data=json.dumps(info)), STRING)))
        for t, c, raw in sorted(msgs, key=lambda m: m[0]):
            writer.write(c, t, raw)
    return path


def recording(rng, *, sensor_hz=1000.0, seconds=2.5, jitter_ns=0, step_s=(0.0, 0.8123, 1.6047, 2.4)):
    """A 1 kHz (``sensor_hz``) recording of SEQ: (stamps ns, values [n, 6], step messages)."""
    n = int(round(seconds * sensor_hz))
    stamps = T0 + np.rint(np.arange(n) * 1e9 / sensor_hz).astype(np.int64)
    if jitter_ns:
        stamps = stamps + rng.integers(-jitter_ns, jitter_ns + 1, n)
    values = rng.normal(scale=20.0, size=(n, 6))
    texts = list(SEQ) + ["END"]
    steps = [(T0 + int(round(s * 1e9)), name) for s, name in zip(step_s, texts)]
    return stamps, values, steps


def expected_forces(values, factor):
    """Block means, computed directly: one loop per output sample."""
    n = len(values) // factor
    return np.array([values[j * factor:(j + 1) * factor].mean(axis=0) for j in range(n)]).astype(np.float32)


# ----------------------------------------------------------------------------- datasets
def small_dataset(rng, *, closed=False, n_dances=3, dtype=np.float32):
    """Dances of uneven length (forces past n_samples are garbage, as in the simulator's
    padding), two subjects, both paper sequences; optionally with closed-loop arrays."""
    seqs = [PAPER_SEQUENCES["sequence1"], PAPER_SEQUENCES["sequence2"], (Step.ST, Step.RT, Step.CCL)]
    k = max(len(seqs[i % 3]) for i in range(n_dances))
    s_max = 700
    forces = rng.normal(scale=15.0, size=(n_dances, s_max, 6)).astype(dtype)
    steps = np.full((n_dances, k), -1, np.int32)
    bounds = np.full((n_dances, k + 1), -1, np.int32)
    n = np.zeros(n_dances, np.int32)
    for r in range(n_dances):
        seq = seqs[r % 3]
        steps[r, : len(seq)] = [int(x) for x in seq]
        b = np.concatenate([[rng.integers(0, 5)], rng.integers(40, 70, len(seq))]).cumsum()
        bounds[r, : len(seq) + 1] = b
        n[r] = b[-1] + rng.integers(0, 8)
    extra = {}
    if closed:
        k1 = k - 1
        dec = np.full((n_dances, k1), -2, np.int32)
        ex = np.full((n_dances, k), -1, np.int32)
        pf = np.full((n_dances, k1), np.nan, np.float32)
        det = np.full((n_dances, k1), -1, np.int32)
        for r in range(n_dances):
            m = int((steps[r] >= 0).sum())
            reached = rng.integers(1, m)  # transitions reached
            dec[r, :reached] = rng.integers(-1, 5, reached)
            ex[r, :m] = rng.integers(-1, 5, m)
            pf[r, :reached] = rng.uniform(0, 150, reached).astype(np.float32)
            det[r, :reached] = np.where(rng.random(reached) < 0.5, -1, rng.integers(0, int(n[r]), reached))
        extra = dict(decisions=dec, executed=ex, peak_force=pf, detected=det)
    return Dataset(forces=forces, n_samples=n, steps=steps, boundaries=bounds,
                   subject=np.array([r % 2 for r in range(n_dances)], np.int32),
                   trial=np.array([r // 2 for r in range(n_dances)], np.int32), rate_hz=100.0,
                   subject_names=("Ann", "Bob"), seed=42, meta={"note": "io test", "x": [1, 2.5]}, **extra)


def assert_same_dances(back, ds, *, meta=True):
    """``back`` holds ``ds``'s dances: forces to float32 (exactly), lengths, steps, boundaries,
    subjects, trials; padded to the longest dance with zeros."""
    r = ds.n_rollouts
    assert back.n_rollouts == r
    np.testing.assert_array_equal(back.n_samples, ds.n_samples)
    assert back.forces.dtype == np.float32
    assert back.forces.shape == (r, int(ds.n_samples.max()), 6)
    for i in range(r):
        n = int(ds.n_samples[i])
        np.testing.assert_array_equal(back.forces[i, :n], ds.forces[i, :n].astype(np.float32))
        assert not back.forces[i, n:].any()
    k = int((ds.steps >= 0).sum(1).max())
    np.testing.assert_array_equal(back.steps, ds.steps[:, :k])
    np.testing.assert_array_equal(back.boundaries, ds.boundaries[:, : k + 1])
    assert back.subject_names == ds.subject_names
    np.testing.assert_array_equal(back.subject, ds.subject)
    np.testing.assert_array_equal(back.trial, ds.trial)
    assert back.rate_hz == ds.rate_hz
    if meta:
        assert back.seed == ds.seed and back.meta == ds.meta
    assert back.closed_loop == ds.closed_loop
    if ds.closed_loop:
        np.testing.assert_array_equal(back.decisions, ds.decisions[:, : k - 1])
        np.testing.assert_array_equal(back.executed, ds.executed[:, :k])
        np.testing.assert_array_equal(back.detected, ds.detected[:, : k - 1])
        np.testing.assert_array_equal(back.peak_force, ds.peak_force[:, : k - 1])  # NaN == NaN here


@pytest.fixture(scope="module")
def ds():
    return small_dataset(np.random.default_rng(3))


@pytest.fixture(scope="module")
def ds_closed():
    return small_dataset(np.random.default_rng(4), closed=True)


# ----------------------------------------------------------------------------- the reader on reference bags
@pytest.mark.parametrize("kind", KINDS)
def test_read_1khz_bag_block_averages_to_100hz(tmp_path, kind):
    rng = np.random.default_rng(0)
    # stamps jitter by up to 0.2 ms (a fifth of a period) and arrive 7 ms late: boundaries come
    # from the first header stamp, the steps from their receive times
    stamps, values, steps = recording(rng, jitter_ns=200_000)
    bag = write_test_bag(bag_path(tmp_path, kind), kind, stamps=stamps, values=values, steps=steps,
                         latency_ns=7_000_000)
    got = dio.read_rosbag(bag, rate_hz=100.0)
    want = expected_forces(values, 10)
    assert got.forces.shape == (1, 250, 6) and got.n_samples.tolist() == [250]
    np.testing.assert_array_max_ulp(got.forces[0], want, maxulp=1)  # float64 means, rounded once to float32
    t0 = int(stamps[0])
    bounds = [math.floor((t - t0) * 100.0 / 1e9 + 0.5) for t, _ in steps]
    assert got.boundaries[0].tolist() == bounds == [0, 81, 160, 240]
    assert got.steps[0].tolist() == [int(Step[s]) for s in SEQ]
    assert got.subject_names == ("subject",) and got.trial.tolist() == [0] and got.seed == -1
    assert got.meta == {"bags": [str(bag)]}


@pytest.mark.parametrize("kind", KINDS)
def test_read_bag_at_the_dataset_rate_and_named_subject(tmp_path, kind):
    rng = np.random.default_rng(1)
    stamps, values, steps = recording(rng, sensor_hz=100.0)
    bag = write_test_bag(bag_path(tmp_path, kind), kind, stamps=stamps, values=values, steps=steps)
    got = dio.read_rosbag(bag, subject="Carol")
    np.testing.assert_array_equal(got.forces[0], values.astype(np.float32))
    assert got.subject_names == ("Carol",)


def test_folder_and_list_of_bags_make_a_padded_multi_dance_dataset(tmp_path):
    rng = np.random.default_rng(2)
    folder = tmp_path / "bags"
    folder.mkdir()
    lengths = {"b_2": 2.5, "a_1": 3.0, "c_3": 2.6}  # written out of name order
    raw = {}
    for (name, sec), kind in zip(lengths.items(), KINDS):
        stamps, values, steps = recording(rng, seconds=sec)
        raw[name] = values
        write_test_bag(bag_path(folder, kind, name), kind, stamps=stamps, values=values, steps=steps)
    (folder / "notes.txt").write_text("not a bag")
    got = dio.read_rosbag(folder, subject=["P", "Q", "P"])
    order = ["a_1", "b_2", "c_3"]  # sorted by name
    assert got.n_samples.tolist() == [300, 250, 260] and got.forces.shape == (3, 300, 6)
    for i, name in enumerate(order):
        np.testing.assert_array_max_ulp(got.forces[i, : got.n_samples[i]], expected_forces(raw[name], 10), maxulp=1)
    assert not got.forces[1, 250:].any()
    assert got.subject_names == ("P", "Q") and got.subject.tolist() == [0, 1, 0]
    assert got.trial.tolist() == [0, 0, 1]  # counted per subject, in bag order
    # a list keeps its order
    bags = sorted(p for p in folder.iterdir() if p.name != "notes.txt")
    listed = dio.read_rosbag([bags[2], bags[0]])
    np.testing.assert_array_equal(listed.forces[0, :260], got.forces[2, :260])
    np.testing.assert_array_equal(listed.forces[1], got.forces[0])


# ----------------------------------------------------------------------------- round trips
@pytest.mark.parametrize("opts", [dict(version=2, storage="mcap"), dict(version=2, storage="sqlite3"), dict(version=1),
                                  dict(version=2, sensor_rate_hz=1000.0), dict(version=1, sensor_rate_hz=300.0)],
                         ids=["mcap", "sqlite3", "ros1", "mcap-1khz", "ros1-300hz"])
def test_rosbag_round_trip(tmp_path, ds, opts):
    out = dio.write_rosbag(ds, tmp_path / "bags", **opts)
    names = sorted(p.name for p in out.iterdir())
    assert names == [f"dance_00{i}" + (".bag" if opts["version"] == 1 else "") for i in range(3)]
    assert_same_dances(dio.read_rosbag(out), ds)


def test_written_bag_follows_the_layout(tmp_path, ds):
    """What ROS tools see: the topics, types, the 1 kHz header stamps and the step messages."""
    from rosbags.highlevel import AnyReader

    out = dio.write_rosbag(ds, tmp_path / "bags", sensor_rate_hz=1000.0)
    with AnyReader([out / "dance_001"]) as r:
        assert {c.topic: c.msgtype for c in r.connections} == {
            dio.WRENCH_TOPIC: WRENCH, dio.STEP_TOPIC: STRING, dio.INFO_TOPIC: STRING}
        w = [c for c in r.connections if c.topic == dio.WRENCH_TOPIC]
        st = [c for c in r.connections if c.topic == dio.STEP_TOPIC]
        stamps = [r.deserialize(raw, c.msgtype).header.stamp for c, _, raw in r.messages(connections=w)]
        words = [(t, r.deserialize(raw, c.msgtype).data) for c, t, raw in r.messages(connections=st)]
    ns = np.array([s.sec * 10**9 + s.nanosec for s in stamps])
    assert len(ns) == 10 * int(ds.n_samples[1]) and set(np.diff(ns).tolist()) == {1_000_000}
    k = int((ds.steps[1] >= 0).sum())
    assert [w_ for _, w_ in words] == [Step(int(s)).name for s in ds.steps[1, :k]] + ["END"]
    assert [round((t - ns[0]) / 1e7) for t, _ in words] == ds.boundaries[1, : k + 1].tolist()


@pytest.mark.parametrize("fmt", ["rosbag", "parquet", "csv", "npz"])
def test_write_dataset_read_dataset_round_trip(tmp_path, ds, ds_closed, fmt):
    for name, data in (("open", ds), ("closed", ds_closed)):
        out = tmp_path / (f"{name}.npz" if fmt == "npz" else name)
        dio.write_dataset(data, out, fmt)
        back = dio.read_dataset(out)
        if fmt == "npz":  # Dataset.save keeps everything, the padding too
            for f in ("forces", "n_samples", "steps", "boundaries", "subject", "trial", "decisions", "executed",
                      "peak_force", "detected"):
                np.testing.assert_array_equal(getattr(back, f), getattr(data, f))
            assert (back.subject_names, back.seed, back.meta) == (data.subject_names, data.seed, data.meta)
            continue
        assert_same_dances(back, data, meta=fmt != "csv")
        if fmt == "csv":  # CSV has no place for them
            assert back.seed == -1 and back.meta == {}


def test_tables_round_trip_float64_and_closed_loop(tmp_path, ds_closed):
    d64 = small_dataset(np.random.default_rng(5), dtype=np.float64)
    for fmt in dio.TABLE_FORMATS:
        for data in (d64, ds_closed):
            out = dio.write_table(data, tmp_path / f"{fmt}-{data.closed_loop}", format=fmt)
            assert sorted(p.name for p in out.iterdir()) == [f"samples.{fmt}", f"steps.{fmt}"]
            back = dio.read_table(out / f"samples.{fmt}", out / f"steps.{fmt}")
            assert_same_dances(back, data, meta=fmt == "parquet")  # float64 rounded to float32 on read
    rows = pq.read_table(tmp_path / "parquet-True" / "steps.parquet").to_pylist()
    assert rows[0]["decision"] is None and rows[1]["decision"] == int(ds_closed.decisions[0, 0])
    assert list(rows[0])[:6] == list(dio.STEP_COLUMNS)


@pytest.mark.slow
def test_read_back_data_fits_and_predicts_the_same(tmp_path):
    data = synthetic_dataset(np.random.default_rng(6), n_trials=1)  # 2 dances: all 12 transitions
    config = EstimatorConfig(n_segments=4, n_mix=1, n_iter=3)
    direct = StepEstimator(config).fit(data).predict(data)
    for fmt in ("rosbag", "parquet"):
        back = dio.read_dataset(dio.write_dataset(data, tmp_path / fmt, fmt))
        np.testing.assert_array_equal(StepEstimator(config).fit(back).predict(back), direct)


@pytest.mark.slow
def test_simulated_dances_round_trip_through_a_bag(tmp_path):
    import jax

    from danceestim import sim

    sim_ds = sim.simulate(["A"], {"s": ["CCL", "NT", "CCR"]}, 1, key=jax.random.key(0))
    for version in (1, 2):
        back = dio.read_rosbag(dio.write_rosbag(sim_ds, tmp_path / f"v{version}", version=version,
                                                sensor_rate_hz=1000.0))
        assert_same_dances(back, sim_ds)


# ----------------------------------------------------------------------------- writing is crash safe
def test_rewrite_replaces_an_export_and_refuses_foreign_folders(tmp_path, ds):
    out = tmp_path / "bags"
    dio.write_rosbag(ds, out)
    dio.write_rosbag(ds.select([0]), out)  # a smaller export replaces the larger one whole
    assert sorted(p.name for p in out.iterdir()) == ["dance_000"]
    assert dio.read_rosbag(out).n_rollouts == 1
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("keep me")
    with pytest.raises(FileExistsError, match="thesis.tex"):
        dio.write_rosbag(ds, mine)
    with pytest.raises(FileExistsError, match="thesis.tex"):
        dio.write_table(ds, mine, format="csv")
    assert [p.name for p in mine.iterdir()] == ["thesis.tex"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bags", "mine"]  # no temp folders left


def test_interrupted_write_leaves_the_old_export(tmp_path, ds, monkeypatch):
    out = tmp_path / "bags"
    dio.write_rosbag(ds, out)
    before = dio.read_rosbag(out)
    calls = []

    def dying(self):  # the second bag never opens: interrupted between two bags
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(self)

    real = Writer2.open
    monkeypatch.setattr(Writer2, "open", dying)
    with pytest.raises(KeyboardInterrupt):
        dio.write_rosbag(ds.select([1, 2]), out)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bags"]
    assert_same_dances(dio.read_rosbag(out), before)
    tables = tmp_path / "tables"
    dio.write_table(ds, tables, format="csv")
    text = (tables / "steps.csv").read_text()
    def interrupted(*a, **kw):  # before the first table is written
        raise KeyboardInterrupt

    monkeypatch.setattr(csv, "writer", interrupted)
    with pytest.raises(KeyboardInterrupt):
        dio.write_table(ds.select([0]), tables, format="csv")
    assert (tables / "steps.csv").read_text() == text
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bags", "tables"]


# ----------------------------------------------------------------------------- optional packages
def test_missing_packages_say_what_to_install(tmp_path, ds, monkeypatch):
    monkeypatch.setitem(sys.modules, "rosbags.highlevel", None)
    with pytest.raises(ImportError, match=r'pip install "danceestim\[rosbag\]"'):
        dio.write_rosbag(ds, tmp_path / "bags")
    assert not (tmp_path / "bags").exists()
    dio.write_table(ds, tmp_path / "t", format="parquet")
    monkeypatch.setitem(sys.modules, "pyarrow.parquet", None)
    with pytest.raises(ImportError, match=r'pip install "danceestim\[parquet\]"'):
        dio.read_table(tmp_path / "t" / "samples.parquet", tmp_path / "t" / "steps.parquet")
    with pytest.raises(ImportError, match=r'pip install "danceestim\[parquet\]"'):
        dio.write_table(ds, tmp_path / "u", format="parquet")


# ----------------------------------------------------------------------------- bag errors
def _steps(*pairs):
    return [(T0 + int(round(s * 1e9)), w) for s, w in pairs]


GOOD_STEPS = ((0.0, "CCL"), (0.8, "NT"), (1.6, "CCR"), (2.4, "END"))


@pytest.mark.usefixtures("user_errors")
@pytest.mark.parametrize("kind", KINDS)
def test_bag_errors_name_bag_and_topic(tmp_path, kind):
    rng = np.random.default_rng(10)
    stamps, values, _ = recording(rng)
    cases = {
        "missing wrench": (dict(stamps=None), r"no topic '/ft_sensor/wrench' \(topics in the bag: /dance/step\)"),
        "missing step": (dict(steps=None), r"no topic '/dance/step'"),
        "wrong type": (dict(wrench_type=STRING), r"topic '/ft_sensor/wrench' carries std_msgs/msg/String, "
                                                 r"expected geometry_msgs/msg/WrenchStamped"),
        "wrong step type": (dict(step_type="geometry_msgs/msg/Vector3"),
                            r"'/dance/step' carries geometry_msgs/msg/Vector3"),
        "unknown step": (dict(steps=_steps((0.0, "CCL"), (0.8, "FOXTROT"), (2.4, "END"))), r"unknown step 'FOXTROT'"),
        "no end": (dict(steps=_steps(*GOOD_STEPS[:3])), r"'/dance/step': no END message"),
        "after end": (dict(steps=_steps(*GOOD_STEPS, (2.45, "CCL"))), r"comes after END"),
        "waltz": (dict(steps=_steps((0.0, "CCL"), (0.8, "RT"), (2.4, "END"))),
                  r"'/dance/step': transition CCL->RT breaks"),
        "one step": (dict(steps=_steps((0.0, "CCL"), (2.4, "END"))), r"needs at least 2 steps"),
        "outside": (dict(steps=_steps(*GOOD_STEPS[:3], (2.6, "END"))), r"END at t = 2.600000 s lies outside the "
                                                                      r"recorded span of '/ft_sensor/wrench'"),
        "before": (dict(steps=_steps((-0.5, "CCL"), *GOOD_STEPS[1:])),
                   r"step 0 \(CCL\) at t = -0.500000 s lies outside"),
        "same sample": (dict(steps=_steps((0.0, "CCL"), (0.801, "NT"), (0.803, "CCR"), (2.4, "END"))),
                        r"CCR \(message 2\) starts at sample 80, not after NT"),
    }
    for name, (kw, match) in cases.items():
        folder = tmp_path / name
        folder.mkdir()
        kw = dict(kw)
        st = kw.pop("steps", _steps(*GOOD_STEPS))
        s = kw.pop("stamps", stamps)
        bag = write_test_bag(bag_path(folder, kind), kind, stamps=s, values=values, steps=st, **kw)
        with pytest.raises(FormatError, match=match) as info:
            dio.read_rosbag(bag)
        assert str(bag) in str(info.value), name


@pytest.mark.usefixtures("user_errors")
def test_wrench_stream_errors(tmp_path):
    rng = np.random.default_rng(11)
    stamps, values, steps = recording(rng)
    back = stamps.copy()
    back[100] = back[98]
    gap = np.delete(stamps, np.arange(500, 502))  # 2 samples lost: an interval of 3 periods
    dup = np.insert(stamps, 301, stamps[300] + 100_000)  # 0.1 ms after the previous one
    nan = values.copy()
    nan[42, 4] = np.nan
    inf = values.copy()
    inf[7, 0] = -np.inf
    cases = [
        (dict(stamps=back, receive=stamps), r"'/ft_sensor/wrench': the header stamps are not increasing: message 100 "
                                            r"is stamped 0.098000 s, message 99 0.099000 s after the first"),
        (dict(stamps=gap, values=np.delete(values, [500, 501], axis=0)),
         r"'/ft_sensor/wrench': a gap in the wrench stream of 0.003000 s \(3.0 sample periods\) after t = 0.499000 s"),
        (dict(stamps=dup, values=np.insert(values, 301, values[300], axis=0)), r"irregular header stamps: message 301"),
        (dict(values=nan), r"'/ft_sensor/wrench': message 42 \(t = 0.042000 s\) has a non-finite My \(nan\)"),
        (dict(values=inf), r"message 7 .* non-finite Fx \(-inf\)"),
        (dict(stamps=stamps[:1], values=values[:1]), r"1 message\(s\); need at least 2"),
    ]
    for i, (kw, match) in enumerate(cases):
        folder = tmp_path / str(i)
        folder.mkdir()
        bag = write_test_bag(bag_path(folder, "mcap"), "mcap", stamps=kw.get("stamps", stamps),
                             values=kw.get("values", values), steps=steps, receive=kw.get("receive"))
        with pytest.raises(FormatError, match=match):
            dio.read_rosbag(bag)


@pytest.mark.usefixtures("user_errors")
def test_sensor_rate_must_be_a_multiple_of_rate_hz(tmp_path):
    rng = np.random.default_rng(12)
    stamps, values, steps = recording(rng, sensor_hz=150.0)
    bag = write_test_bag(bag_path(tmp_path, "ros1"), "ros1", stamps=stamps, values=values, steps=steps)
    with pytest.raises(FormatError, match=r"the sensor rate \(150 Hz, from the header stamps\) is not an integer "
                                          r"multiple of rate_hz=100"):
        dio.read_rosbag(bag)
    assert dio.read_rosbag(bag, rate_hz=50.0).n_samples.tolist() == [125]  # 3 x 50 Hz is fine
    # a 1002 Hz clock is "10 x 100 Hz" to 0.2 %, but drifts 5 samples over 25 s
    slow = T0 + np.rint(np.arange(25_000) * 1e9 / 1002.0).astype(np.int64)
    folder = tmp_path / "drift"
    folder.mkdir()
    bag = write_test_bag(bag_path(folder, "mcap"), "mcap", stamps=slow, values=np.zeros((25_000, 6)), steps=steps)
    with pytest.raises(FormatError, match=r"drifts 4.99 samples"):
        dio.read_rosbag(bag)


@pytest.mark.usefixtures("user_errors")
def test_bad_paths_and_arguments(tmp_path, ds):
    # (matched on the path: MissingFileError's str() shows only its filename, an OSError's format)
    with pytest.raises(MissingFileError, match=re.escape(str(tmp_path / "nothing"))):
        dio.read_rosbag(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FormatError, match="no ROS bags in this folder"):
        dio.read_rosbag(tmp_path / "empty")
    (tmp_path / "x.bag").write_bytes(b"not a bag")
    with pytest.raises(FormatError, match=r"x.bag: not a readable ROS bag"):
        dio.read_rosbag(tmp_path / "x.bag")
    out = dio.write_rosbag(ds, tmp_path / "bags")
    with pytest.raises(ValueError, match=r"subject: 1 name\(s\) for 3 bag\(s\)"):
        dio.read_rosbag(out, subject=["A"])
    with pytest.raises(FormatError, match=r"no topic '/robot/ft'"):
        dio.read_rosbag(out, wrench_topic="/robot/ft")
    with pytest.raises(ValueError, match="rate_hz must be"):
        dio.read_rosbag(out, rate_hz=0.0)
    with pytest.raises(ValueError, match=r"sensor_rate_hz=250 must be an integer multiple"):
        dio.write_rosbag(ds, tmp_path / "b2", sensor_rate_hz=250.0)
    with pytest.raises(ValueError, match="version must be 1"):
        dio.write_rosbag(ds, tmp_path / "b2", version=3)
    with pytest.raises(ValueError, match="storage must be"):
        dio.write_rosbag(ds, tmp_path / "b2", storage="db3")
    with pytest.raises(ValueError, match="format must be one of npz, rosbag, parquet, csv"):
        dio.write_dataset(ds, tmp_path / "b2", "hdf5")
    with pytest.raises(TypeError, match="not an option for npz"):
        dio.write_dataset(ds, tmp_path / "d.npz", "npz", version=1)
    with pytest.raises(MissingFileError, match="nothing.npz"):
        dio.read_dataset(tmp_path / "nothing.npz")
    with pytest.raises(FormatError, match="no dataset here"):
        dio.read_dataset(tmp_path / "empty")
    assert not (tmp_path / "b2").exists()


# ----------------------------------------------------------------------------- table errors
def _csv(path, header, rows):
    path.write_text("\n".join([",".join(header)] + [",".join(map(str, r)) for r in rows]) + "\n")
    return path


def _tables(tmp_path, ds, fmt="csv"):
    out = dio.write_table(ds.select([0]), tmp_path / f"t-{fmt}", format=fmt)
    return out / f"samples.{fmt}", out / f"steps.{fmt}"


def _edit_csv(path, column, row, value):
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    cells = lines[row + 1].split(",")
    cells[header.index(column)] = value
    lines[row + 1] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.usefixtures("user_errors")
def test_table_errors(tmp_path, ds):
    cases = [
        ("samples", "fx", 3, "strong", r"samples.csv: column 'fx', line 5: 'strong' is not a number"),
        ("samples", "tz", 2, "nan", r"samples.csv: column 'tz', line 4: nan \(values must be finite\)"),
        ("samples", "fy", 2, "", r"samples.csv: column 'fy', line 4: missing value"),
        ("samples", "t", 5, "0.0512", r"t of dance 0 is not uniform at 100 Hz: line 7 has t = 0.0512 s"),
        ("steps", "step", 1, "TANGO", r"steps.csv: column 'step', line 3: unknown step 'TANGO'"),
        ("steps", "start", 1, "3.5", r"steps.csv: column 'start', line 3: '3.5' is not an integer"),
        ("steps", "step", 1, "RT", r"dance 0: transition CCL->RT breaks the waltz rules"),
        ("steps", "end", 1, "999", r"ends at sample 999, the next \(line 4\) starts at"),
        ("steps", "trial", 2, "9", r"column 'trial' must be the same on all its steps"),
        ("steps", "dance", 0, "7", r"dance\(s\) \[7\] have steps but no samples"),
    ]
    for i, (table, col, row, value, match) in enumerate(cases):
        samples, steps = _tables(tmp_path / str(i), ds)
        _edit_csv(samples if table == "samples" else steps, col, row, value)
        with pytest.raises(FormatError, match=match):
            dio.read_table(samples, steps)
    samples, steps = _tables(tmp_path / "cols", ds)
    _csv(samples, ["dance", "t", "fx"], [[0, 0.0, 1.0]])
    with pytest.raises(FormatError, match=r"the samples table has no column\(s\) fy, fz, tx, ty, tz"):
        dio.read_table(samples, steps)
    samples, steps = _tables(tmp_path / "rate", ds)
    with pytest.raises(FormatError, match=r"not uniform at 50 Hz"):
        dio.read_table(samples, steps, rate_hz=50.0)
    txt = samples.with_suffix(".txt")
    txt.write_text("dance,t\n")
    with pytest.raises(FormatError, match=r"unknown table format '.txt'"):
        dio.read_table(txt, steps)
    with pytest.raises(MissingFileError, match="none.csv"):
        dio.read_table(tmp_path / "none.csv", steps)


@pytest.mark.usefixtures("user_errors")
def test_parquet_table_errors(tmp_path, ds):
    samples, steps = _tables(tmp_path, ds, "parquet")
    # as another tool writes them: without danceestim's metadata (and its digest), which the edits would break
    good_samples, good_steps = (pq.read_table(p).replace_schema_metadata(None) for p in (samples, steps))
    pq.write_table(good_samples, samples)

    def put(path, table, column, array):
        pq.write_table(table.set_column(table.column_names.index(column), column, array), path)

    n = good_steps.num_rows
    put(steps, good_steps, "start", pa.array(np.arange(n, dtype=np.float64)))
    with pytest.raises(FormatError, match=r"column 'start' must hold integers, got double"):
        dio.read_table(samples, steps)
    put(steps, good_steps, "step", pa.array(np.arange(n)))
    with pytest.raises(FormatError, match=r"column 'step' must hold strings, got int64"):
        dio.read_table(samples, steps)
    pq.write_table(good_steps, steps)
    fx = good_samples.column("fx").to_numpy().copy()
    fx[5] = np.nan
    put(samples, good_samples, "fx", pa.array(fx))
    with pytest.raises(FormatError, match=r"column 'fx', row 5: nan \(values must be finite\)"):
        dio.read_table(samples, steps)
    put(samples, good_samples, "fx", pa.array([None] + fx[1:].tolist(), pa.float32()))
    with pytest.raises(FormatError, match=r"column 'fx', row 0: missing value"):
        dio.read_table(samples, steps)
    pq.write_table(good_samples.select([c for c in good_samples.column_names if c != "t"]), samples)
    with pytest.raises(FormatError, match=r"the samples table has no column\(s\) t"):
        dio.read_table(samples, steps)
    both = tmp_path / "t-parquet"
    dio.write_table(ds, tmp_path / "csvs", format="csv")
    for p in (tmp_path / "csvs").iterdir():
        p.rename(both / p.name)
    with pytest.raises(FormatError, match="holds both CSV and Parquet tables"):
        dio.read_dataset(both)


def test_user_written_csv_with_string_ids_and_no_subject_columns(tmp_path):
    """A table written by hand: string dance ids, seconds at 50 Hz, no subject/trial columns."""
    rng = np.random.default_rng(13)
    x = rng.normal(size=(2, 40, 6))
    rows = [[d, repr(j / 50.0), *x[i, j].tolist()] for i, d in enumerate(["walk-b", "walk-a"]) for j in range(40)]
    samples = _csv(tmp_path / "s.csv", dio.SAMPLE_COLUMNS, rows)
    steps = _csv(tmp_path / "k.csv", ["dance", "step", "start", "end"],
                 [["walk-a", "NT", 0, 12], ["walk-a", "ST", 12, 30], ["walk-b", "ccl", 3, 20],
                  ["walk-b", "CCR", 20, 40]])
    got = dio.read_table(samples, steps)
    assert got.rate_hz == 50.0 and got.n_samples.tolist() == [40, 40]
    np.testing.assert_array_equal(got.forces, x.astype(np.float32))  # dances in samples order
    assert got.steps.tolist() == [[0, 1], [2, 4]] and got.boundaries.tolist() == [[3, 20, 40], [0, 12, 30]]
    assert got.subject_names == ("subject",) and got.trial.tolist() == [0, 1]
