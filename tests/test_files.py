"""danceestim.files: crash-safe writes (stale temp files, errors naming the target), typed columns and the
Parquet writer; runs' Parquet copies."""

import os
import pathlib
import re
import time

import pytest

from danceestim import files
from danceestim.experiments import runs

pq = pytest.importorskip("pyarrow.parquet")


def test_typed_columns_from_csv_text_and_native_values():
    rows = [{"s": "A", "i": "1", "f": "0.5", "b": "True", "e": "", "mix": "1"},
            {"s": "C", "i": "-2", "f": "nan", "b": "False", "e": "", "mix": "x"}]
    cols = files.typed_columns(rows)
    assert cols["s"] == ["A", "C"] and cols["i"] == [1, -2] and cols["b"] == [True, False]
    assert cols["f"][0] == 0.5 and cols["f"][1] != cols["f"][1]  # nan stays a float
    assert cols["e"] == [None, None] and cols["mix"] == ["1", "x"]  # any non-number text: a str column
    native = files.typed_columns([{"n": 1, "x": 2.0, "m": None}, {"n": 3, "x": 1.5, "m": 4}])
    assert native == {"n": [1, 3], "x": [2.0, 1.5], "m": [None, 4]}
    assert files.typed_columns([{"x": 1.0}, {"x": 2}])["x"] == [1.0, 2.0]  # ints among floats: floats
    with pytest.raises(ValueError, match="no rows and no fieldnames"):
        files.typed_columns([])


def test_write_parquet_round_trip_and_atomic(tmp_path, monkeypatch):
    path = tmp_path / "t.parquet"
    files.write_parquet(path, [{"a": "1", "b": "x"}, {"a": "2", "b": "y"}])
    t = pq.read_table(path)
    assert t.to_pydict() == {"a": [1, 2], "b": ["x", "y"]} and str(t.schema.field("a").type) == "int64"
    before = path.read_bytes()

    def fail(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(pq, "write_table", fail)
    with pytest.raises(OSError, match="disk full"):
        files.write_parquet(path, [{"a": 3}])
    assert path.read_bytes() == before and [p.name for p in tmp_path.iterdir()] == ["t.parquet"]


def test_parquet_copies_beside_each_csv(tmp_path):
    files.write_csv(tmp_path / "cells.csv", [{"k": 1, "rate": 87.5}, {"k": 2, "rate": ""}])
    files.write_csv(tmp_path / "other.csv", [{"z": 1}])
    assert runs.write_parquet_copies(tmp_path, ("cells.csv", "closed_loop_*.csv")) == ["cells.parquet"]
    assert pq.read_table(tmp_path / "cells.parquet").to_pydict() == {"k": [1, 2], "rate": [87.5, None]}
    assert not (tmp_path / "other.parquet").exists()
    runs.drop_parquet_copies(tmp_path, ("cells.csv",))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cells.csv", "other.csv"]
    assert runs.parquet_names(("cells.csv", "closed_loop_*.csv")) == ("cells.parquet", "closed_loop_*.parquet")


def test_parquet_copies_without_pyarrow_print_a_note(tmp_path, monkeypatch, capsys):
    import importlib.util

    files.write_csv(tmp_path / "cells.csv", [{"k": 1}])
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "pyarrow" else real(name, *a))
    assert runs.write_parquet_copies(tmp_path, ("cells.csv",)) == []
    assert "pip install \"danceestim[parquet]\"" in capsys.readouterr().out
    assert not list(pathlib.Path(tmp_path).glob("*.parquet"))


def test_missing_file_error_prints_its_message():
    from danceestim.errors import FormatError, MissingFileError

    e = MissingFileError("no dataset file at x.npz", "x.npz")
    assert str(e) == "no dataset file at x.npz" and e.filename == "x.npz"
    assert isinstance(e, FormatError) and isinstance(e, FileNotFoundError)


def _dead_pid() -> int:
    """A process id no process can have (above the kernel's pid_max)."""
    try:
        return int(pathlib.Path("/proc/sys/kernel/pid_max").read_text()) + 1
    except OSError:
        return 2**22 + 1


def test_a_save_removes_what_a_killed_writer_left(tmp_path):
    target = tmp_path / "data.npz"
    old = time.time() - 3600
    dead = tmp_path / f".data.npz.{_dead_pid()}.0123abcd.tmp"  # a writer killed an hour ago
    live = tmp_path / f".data.npz.{os.getppid()}.0123abcd.tmp"  # a writer still running
    new = tmp_path / f".data.npz.{_dead_pid()}.89abcdef.tmp"  # written after this process started
    other = tmp_path / f".other.npz.{_dead_pid()}.0123abcd.tmp"  # another target's
    for p in (dead, live, new, other):
        p.write_bytes(b"x" * 100)
    for p in (dead, live, other):
        os.utime(p, (old, old))
    files.write_bytes(target, b"payload")
    assert target.read_bytes() == b"payload"
    assert not dead.exists() and live.exists() and new.exists() and other.exists()
    assert files.remove_stale_temps(tmp_path / "other.npz") == [other]


def test_write_errors_name_the_target_not_the_temp_file(tmp_path):
    with pytest.raises(IsADirectoryError, match=re.escape(str(tmp_path))) as info:
        files.write_text(tmp_path, "x")
    assert ".tmp" not in str(info.value)
    unwritable = pathlib.Path("/proc/self/result.json")  # no file can be created there, not even by root
    with pytest.raises(OSError) as info:
        files.write_json(unwritable, {"a": 1})
    assert str(unwritable) in str(info.value) and ".tmp" not in str(info.value)
    assert not list(tmp_path.glob(".*.tmp"))


def test_a_run_folder_loses_the_temp_files_and_probes_of_dead_writers_only(tmp_path):
    dead, live = _dead_pid(), os.getppid()
    names = {f".results.json.{dead}.0123abcd.tmp": False, f".results.json.{live}.0123abcd.tmp": True,
             f".probe.{dead}.ab12": False, f".probe.{live}.ab12": True, f".other.txt.{dead}.0123abcd.tmp": True}
    for n in names:
        (tmp_path / n).write_text("x")
    runs.clean_temp_files(tmp_path, ["results.json"])
    assert {n: (tmp_path / n).exists() for n in names} == names
    assert files.temp_owner(f".a.b.npz.{dead}.0123abcd.tmp") == ("a.b.npz", dead)
    assert files.temp_owner("a.npz") is None and files.writer_gone(dead) and not files.writer_gone(live)


def test_json_digest_is_the_form_written_files_carry():
    """The canonical JSON and its SHA-256 are pinned: sidecars, decider headers, bag/Parquet digests and run
    fingerprints written by earlier versions must still verify."""
    obj = {"b": 1, "a": [1, 2.5, None, True], "c": {"z": "é ü 日本", "y": float("nan"), "x": float("inf")}}
    assert files.canonical_json(obj) == (
        b'{"a":[1,2.5,null,true],"b":1,"c":{"x":Infinity,"y":NaN,"z":"\\u00e9 \\u00fc \\u65e5\\u672c"}}')
    assert files.canonical_json(obj, compact=False).startswith(b'{"a": [1, 2.5, null, true], "b": 1,')
    assert files.json_digest(obj) == "1aa9dd233b6be5e60ad3ca18d9111abfcceab01658a0a3d3312d0754254cd0a6"
    assert files.json_digest(obj, b"\x00\x01\x02program", compact=False) == (
        "879ce8d28a9192e77de9d7c2d2d4e8c083b366ab82c7c2632ff107b6c9012d5a")
    with pytest.raises(TypeError):
        files.json_digest({"x": object()})
    assert files.canonical_json({"x": object}, default=lambda v: "obj") == b'{"x":"obj"}'
