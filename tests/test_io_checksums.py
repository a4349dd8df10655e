"""danceestim.io: what it writes, it verifies on read.

Written bags carry a SHA-256 in ``/dance/info`` (rosbag2 folders also in metadata.yaml), written
Parquet files page checksums and a SHA-256 in their schema metadata. A changed byte anywhere
in such a file reads as a FormatError or as the very same data, never as other data; files
without a digest (other tools') read as before. Bad argument types to the readers and
writers are our own TypeError/ValueError naming the argument.
"""

import json
import pathlib

import numpy as np
import pytest

pytest.importorskip("rosbags")
pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")

from test_io import assert_same_dances, small_dataset, write_test_bag  # noqa: E402

import danceestim  # noqa: E402
from danceestim import Step  # noqa: E402
from danceestim import io as dio  # noqa: E402
from danceestim.data import Dataset  # noqa: E402
from danceestim.errors import FormatError  # noqa: E402

BAGS = {"mcap": dict(version=2, storage="mcap"), "sqlite3": dict(version=2, storage="sqlite3"), "ros1": dict(version=1)}
KINDS = (*BAGS, "parquet")
DIGEST = "does not match the SHA-256 digest written with it"


def tiny(closed=True):
    """One short dance (24 samples, 3 steps), closed loop: every kind of content in a few KB."""
    rng = np.random.default_rng(5)
    extra = {}
    if closed:
        extra = dict(decisions=np.array([[1, -1]], np.int32), executed=np.array([[0, 1, -1]], np.int32),
                     peak_force=np.array([[12.5, np.nan]], np.float32), detected=np.array([[9, -1]], np.int32))
    return Dataset(forces=rng.normal(scale=15.0, size=(1, 24, 6)).astype(np.float32),
                   n_samples=np.array([24], np.int32),
                   steps=np.array([[int(Step.CCL), int(Step.NT), int(Step.CCR)]], np.int32),
                   boundaries=np.array([[1, 8, 15, 23]], np.int32), subject=np.array([1], np.int32),
                   trial=np.array([2], np.int32), rate_hz=100.0, subject_names=("Ann", "Bob"), seed=7,
                   meta={"note": "checksum test", "x": [1, 2.5]}, **extra)


def export(ds, folder, kind):
    """(the exported folder, a reader of it)."""
    if kind == "parquet":
        out = dio.write_table(ds, folder, format="parquet")
        return out, lambda: dio.read_table(out / "samples.parquet", out / "steps.parquet")
    out = dio.write_rosbag(ds, folder, **BAGS[kind])
    return out, lambda: dio.read_rosbag(out)


def bag_info(out):
    """The one bag's /dance/info object and its (stamps, values, step messages)."""
    from rosbags.highlevel import AnyReader

    bag = next(p for p in out.iterdir())
    with AnyReader([bag]) as r:
        msgs = {c.topic: [] for c in r.connections}
        for c, t, raw in r.messages():
            msgs[c.topic].append((t, r.deserialize(raw, c.msgtype)))
    info = json.loads(msgs[dio.INFO_TOPIC][0][1].data)
    w = msgs[dio.WRENCH_TOPIC]
    stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for _, m in w]
    values = [[m.wrench.force.x, m.wrench.force.y, m.wrench.force.z, m.wrench.torque.x, m.wrench.torque.y,
               m.wrench.torque.z] for _, m in w]
    return bag, info, stamps, values, [(t, m.data) for t, m in msgs[dio.STEP_TOPIC]]


def reads_same_or_fails(read, ds, where):
    try:
        got = read()
    except FormatError:
        return "error"
    try:
        assert_same_dances(got, ds)
    except AssertionError as exc:
        raise AssertionError(f"{where}: a changed byte read as other data") from exc
    return "same"


# ----------------------------------------------------------------------------- round trips
@pytest.mark.parametrize("kind", KINDS)
def test_written_files_carry_a_digest_and_read_back_whole(tmp_path, kind):
    ds = small_dataset(np.random.default_rng(3), closed=True)
    out, read = export(ds, tmp_path / kind, kind)
    assert_same_dances(read(), ds)
    if kind == "parquet":
        for name in ("samples.parquet", "steps.parquet"):
            meta = json.loads(pq.read_table(out / name).schema.metadata[b"danceestim"])
            assert len(meta[dio.DIGEST_KEY]) == 64
            assert pq.ParquetFile(out / name).metadata.row_group(0).num_rows > 0
    else:
        assert dio.read_rosbag(out, rate_hz=50.0).n_samples.tolist() == (ds.n_samples // 2).tolist()  # same stream
        bag, info, *_ = bag_info(dio.write_rosbag(ds.select([0]), tmp_path / "one", **BAGS[kind]))
        assert len(info[dio.DIGEST_KEY]) == 64
        if kind != "ros1":
            assert dio.MARK_KEY in (bag / "metadata.yaml").read_text()


# ----------------------------------------------------------------------------- changed bytes
@pytest.mark.parametrize("kind", KINDS)
def test_a_changed_byte_is_an_error_or_the_same_data(tmp_path, kind):
    """Flip bytes across every file of a written dance (a stride through each, every byte of
    some force values): each read fails with a FormatError or returns the data unchanged."""
    ds = tiny()
    out, read = export(ds, tmp_path / kind, kind)
    assert_same_dances(read(), ds)
    payloads = [np.float64(ds.forces[0, j, c]).tobytes() if kind != "parquet" else ds.forces[0, j, c].tobytes()
                for j, c in ((0, 0), (23, 5))]  # the first and last sample
    seen = {"error": 0, "same": 0}
    errors_in_payload = 0
    for f in sorted(p for p in out.rglob("*") if p.is_file()):
        data = f.read_bytes()
        stride = max(1, len(data) // 32) | 1  # ~32 positions a file, odd: not always the same byte of a word
        positions = set(range(len(data) % stride, len(data), stride))
        values = [i + k for v in payloads for i in [data.find(v)] if i >= 0 for k in range(len(v))]
        for n, pos in enumerate(sorted(positions | set(values))):
            bad = bytearray(data)
            bad[pos] ^= (0x01, 0x10, 0x80)[n % 3]
            f.write_bytes(bytes(bad))
            try:
                got = reads_same_or_fails(read, ds, f"{f.name} byte {pos}")
            finally:
                f.write_bytes(data)
            seen[got] += 1
            errors_in_payload += pos in values and got == "error"
    assert seen["error"] > 10 and errors_in_payload == sum(map(len, payloads))  # any byte of a force value
    assert_same_dances(read(), ds)


@pytest.mark.parametrize("kind", BAGS)
def test_a_changed_force_value_names_the_digest(tmp_path, kind):
    """One bit of one force value, in a bag that stays valid: only the digest can tell."""
    ds = tiny()
    out, read = export(ds, tmp_path / kind, kind)
    f = next(p for p in out.rglob("*") if p.suffix in (".mcap", ".db3", ".bag"))
    data = bytearray(f.read_bytes())
    i = data.find(np.float64(ds.forces[0, 11, 2]).tobytes())
    data[i] ^= 0x01  # the lowest mantissa bit: 1e-15 N off
    f.write_bytes(bytes(data))
    with pytest.raises(FormatError, match=DIGEST) as info:
        read()
    assert str(out) in str(info.value)


@pytest.mark.skipif(int(pa.__version__.split(".")[0]) < 15, reason="Parquet page checksums need pyarrow 15")
def test_a_parquet_page_checksum_catches_a_changed_force(tmp_path):
    ds = tiny()
    out, read = export(ds, tmp_path / "t", "parquet")
    f = out / "samples.parquet"
    data = bytearray(f.read_bytes())
    i = data.find(ds.forces[0, 11, 2].tobytes())
    data[i] ^= 0x01
    f.write_bytes(bytes(data))
    with pytest.raises(FormatError, match=r"samples.parquet: cannot read the Parquet file .*(CRC|checksum)"):
        read()


@pytest.mark.usefixtures("user_errors")
def test_rewritten_parquet_with_other_content_is_an_error(tmp_path):
    """Rewritten by a tool that keeps the schema metadata: the digest no longer fits the content."""
    ds = tiny()
    out, read = export(ds, tmp_path / "t", "parquet")
    samples = pq.read_table(out / "samples.parquet")
    fx = samples.column("fx").to_numpy().copy()
    fx[3] += 1.0
    pq.write_table(samples.set_column(2, "fx", pa.array(fx)), out / "samples.parquet")
    with pytest.raises(FormatError, match=rf"samples.parquet: its content {DIGEST}"):
        read()
    dio.write_table(ds, out, format="parquet")
    steps = pq.read_table(out / "steps.parquet")
    meta = json.loads(steps.schema.metadata[b"danceestim"])
    for key, value in (("seed", 8), ("subject_names", ["Ann", "Eve"]), ("rate_hz", 50.0)):
        edited = dict(meta, **{key: value})
        pq.write_table(steps.replace_schema_metadata({b"danceestim": json.dumps(edited)}), out / "steps.parquet")
        with pytest.raises(FormatError, match=rf"steps.parquet: its content {DIGEST}"):
            read()
    pq.write_table(steps.replace_schema_metadata({b"danceestim": json.dumps(dict(meta, sha256="abc"))}),
                   out / "steps.parquet")
    with pytest.raises(FormatError, match=r"steps.parquet: the danceestim metadata: bad 'sha256': 'abc'"):
        read()
    pq.write_table(steps.replace_schema_metadata({b"dancEestim": json.dumps(meta)}), out / "steps.parquet")
    with pytest.raises(FormatError, match=r"steps.parquet: the schema metadata b'dancEestim' holds danceestim's"):
        read()
    pq.write_table(steps.replace_schema_metadata(None), out / "steps.parquet")
    with pytest.raises(FormatError, match=r"steps.parquet: has no danceestim metadata, though .*samples.parquet"):
        read()


def test_parquet_without_a_digest_reads_as_before(tmp_path):
    ds = tiny()
    out, read = export(ds, tmp_path / "t", "parquet")
    for name in ("samples.parquet", "steps.parquet"):  # an older export: the metadata without the digest
        t = pq.read_table(out / name)
        meta = json.loads(t.schema.metadata[b"danceestim"])
        del meta[dio.DIGEST_KEY]
        pq.write_table(t.replace_schema_metadata({b"danceestim": json.dumps(meta)}), out / name)
    assert_same_dances(read(), ds)
    for name in ("samples.parquet", "steps.parquet"):  # another tool's tables: no metadata at all
        pq.write_table(pq.read_table(out / name).replace_schema_metadata(None), out / name)
    got = read()
    np.testing.assert_array_equal(got.forces, ds.forces)
    np.testing.assert_array_equal(got.boundaries, ds.boundaries)
    assert got.seed == -1 and got.meta == {} and got.subject_names == ("Bob",)  # what only the metadata holds


# ----------------------------------------------------------------------------- bags from other writers
@pytest.mark.usefixtures("user_errors")
@pytest.mark.parametrize("kind", BAGS)
def test_bag_rewritten_by_another_writer_is_checked_by_its_info(tmp_path, kind):
    """The same messages through rosbags' own writer read the same; an edited info value, a
    bad digest or the info on another topic are errors; without the digest it reads as before."""
    ds = tiny()
    _, info, stamps, values, steps = bag_info(dio.write_rosbag(ds, tmp_path / "orig", **BAGS[kind]))

    def rewrite(name, info, *, steps=steps, info_topic=dio.INFO_TOPIC):
        folder = tmp_path / name
        folder.mkdir()
        path = folder / ("bag.bag" if kind == "ros1" else "bag")
        return write_test_bag(path, kind, stamps=stamps, values=values, steps=steps, info=info, info_topic=info_topic)

    assert_same_dances(dio.read_rosbag(rewrite("same", info)), ds)
    for key, value in (("subject", "Ann"), ("trial", 3), ("seed", 8), ("meta", {}), ("rate_hz", 50.0),
                       ("closed_loop", dict(info["closed_loop"], peak_force=[12.0, None]))):
        bag = rewrite(f"edit-{key}", dict(info, **{key: value}))
        with pytest.raises(FormatError, match=rf"{bag}: its content {DIGEST}"):
            dio.read_rosbag(bag)
    later = [(t + (10_000_000 if w == "NT" else 0), w) for t, w in steps]  # a boundary one sample later
    with pytest.raises(FormatError, match=DIGEST):
        dio.read_rosbag(rewrite("edit-step", info, steps=later))
    for i, bad in enumerate(("ab" * 31, 42, "G" * 64)):
        with pytest.raises(FormatError, match=r"topic '/dance/info': bad 'sha256'"):
            dio.read_rosbag(rewrite(f"bad-{i}", dict(info, sha256=bad)))
    with pytest.raises(FormatError, match=r"topic '/dance/infO' holds a danceestim dance info message, which belongs"):
        dio.read_rosbag(rewrite("moved", info, info_topic="/dance/infO"))
    foreign = {k: v for k, v in info.items() if k != dio.DIGEST_KEY}  # an older export, or edited by hand
    foreign["seed"] = 8
    got = dio.read_rosbag(rewrite("no-digest", foreign))
    assert got.seed == 8 and got.subject_names == ds.subject_names
    np.testing.assert_array_equal(got.forces, ds.forces)


@pytest.mark.parametrize("kind", ("mcap", "sqlite3"))
def test_metadata_yaml_records_the_digest_too(tmp_path, kind):
    """A rosbag2 folder's metadata.yaml names the info topic: renamed there, the info message
    vanishes from the bag, which its custom_data mark tells."""
    out = dio.write_rosbag(tiny(), tmp_path / "b", **BAGS[kind])
    meta = out / "dance_000" / "metadata.yaml"
    text = meta.read_text()
    meta.write_text(text.replace("name: /dance/info", "name: /dance/infO"))
    with pytest.raises(FormatError, match=r"metadata.yaml records the digest of a bag written by danceestim.io"):
        dio.read_rosbag(out)
    mark = text.split(dio.MARK_KEY + ":")[1].split()[0]
    meta.write_text(text.replace(mark, mark[::-1]))
    with pytest.raises(FormatError, match=r"but the bag holds another digest \(or none\)"):
        dio.read_rosbag(out)


# ----------------------------------------------------------------------------- bad arguments
def _ours(excinfo) -> bool:
    """The error was raised by danceestim's own code (not inside Python, numpy, rosbags, pyarrow)."""
    package = pathlib.Path(danceestim.__file__).resolve().parent
    return package in pathlib.Path(str(excinfo.traceback[-1].path)).resolve().parents


@pytest.mark.usefixtures("user_errors")
def test_bad_arguments_are_our_errors_naming_them(tmp_path):
    ds = tiny()
    bags = dio.write_rosbag(ds, tmp_path / "bags")
    tables = dio.write_table(ds, tmp_path / "tables")
    s, k = tables / "samples.parquet", tables / "steps.parquet"
    cases = [
        (lambda: dio.read_rosbag(None), TypeError, r"path must be a bag or folder path .* got NoneType"),
        (lambda: dio.read_rosbag(3), TypeError, r"path must be .* got int"),
        (lambda: dio.read_rosbag(b"bags"), TypeError, r"path must be .* got bytes"),
        (lambda: dio.read_rosbag({"a": 1}), TypeError, r"path must be .* got dict"),
        (lambda: dio.read_rosbag(np.array([str(bags)])), TypeError, r"path must be .* got ndarray"),
        (lambda: dio.read_rosbag(""), ValueError, r"path must be a path, got an empty string"),
        (lambda: dio.read_rosbag("a\0b"), ValueError, r"path must be a path, got 'a\\x00b', which holds a NUL"),
        (lambda: dio.read_rosbag([None]), TypeError, r"path\[0\] must be a path \(a str or os.PathLike\), got None"),
        (lambda: dio.read_rosbag([bags / "dance_000", [bags]]), TypeError, r"path\[1\] must be a path .* got list"),
        (lambda: dio.read_rosbag(bags, subject=[["A"]]), TypeError, r"subject names must be strings, got \['A'\]"),
        (lambda: dio.read_rosbag(bags, wrench_topic=None), TypeError, r"wrench_topic must be a non-empty string"),
        (lambda: dio.read_rosbag(bags, rate_hz="100"), TypeError, r"rate_hz must be a real number"),
        (lambda: dio.read_table(None, k), TypeError, r"samples must be a path \(a str or os.PathLike\), got NoneType"),
        (lambda: dio.read_table(s, [k, k]), TypeError, r"steps must be a path .* got list"),
        (lambda: dio.read_table(s, k, rate_hz=[100]), TypeError, r"rate_hz must be a real number"),
        (lambda: dio.read_dataset(None), TypeError, r"path must be a dataset file or folder path .* got NoneType"),
        (lambda: dio.read_dataset(2.5), TypeError, r"path must be .* got float"),
        (lambda: dio.read_dataset(bags, version=1), TypeError, r"version: not an option for ROS bags"),
        (lambda: dio.read_dataset(tables, subject="A"), TypeError, r"subject: not an option for parquet tables"),
        (lambda: dio.write_rosbag(None, tmp_path / "o"), TypeError, r"dataset must be a danceestim.data.Dataset"),
        (lambda: dio.write_rosbag([[1.0, 2.0], [3.0]], tmp_path / "o"), TypeError, r"dataset must be .* got list"),
        (lambda: dio.write_rosbag(ds, None), TypeError, r"folder must be a path .* got NoneType"),
        (lambda: dio.write_rosbag(ds, [tmp_path]), TypeError, r"folder must be a path .* got list"),
        (lambda: dio.write_rosbag(ds, tmp_path / "o", version="2"), TypeError, r"version must be an integer"),
        (lambda: dio.write_rosbag(ds, tmp_path / "o", storage=np.array(["mcap"])), ValueError, r"storage must be"),
        (lambda: dio.write_rosbag(ds, tmp_path / "o", sensor_rate_hz="1k"), TypeError, r"sensor_rate_hz must be"),
        (lambda: dio.write_table(ds, None), TypeError, r"folder must be a path .* got NoneType"),
        (lambda: dio.write_table(ds, tmp_path / "o", format=None), ValueError, r"format must be one of parquet, csv"),
        (lambda: dio.write_table(ds, tmp_path / "o", format=["csv"]), ValueError, r"format must be one of"),
        (lambda: dio.write_dataset(ds, None, "npz"), TypeError, r"out must be a path .* got NoneType"),
        (lambda: dio.write_dataset(ds, 5, "rosbag"), TypeError, r"out must be a path .* got int"),
        (lambda: dio.write_dataset(ds, tmp_path / "o", None), ValueError, r"format must be one of npz, rosbag"),
        (lambda: dio.write_dataset(ds, tmp_path / "o", "rosbag", foo=1), TypeError, r"foo: not an option for ROS bags"),
        (lambda: dio.write_dataset([[1], [2, 3]], tmp_path / "o.npz", "npz"), TypeError, r"dataset must be a"),
    ]
    for i, (call, kind, match) in enumerate(cases):
        with pytest.raises(kind, match=match) as excinfo:
            call()
        assert _ours(excinfo), (i, match, excinfo.traceback[-1])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bags", "tables"]  # nothing written
