"""The merge of a sweep's finished shards into what one unsharded run writes.

:func:`merge_shards` checks that the shards agree (same config, same version, one folder per
shard, all of them, each complete, none still being written, every row as its shard wrote
it) and writes what one unsharded run writes: the same ``cells.csv`` (rows, columns, row
order, fingerprints), ``nn_tradeoff.csv``, ``population.csv``, figures, ``summary.json``,
``run.json``, ``config.json`` and the simulated dances, so the merged folder resumes as one.
A shard draws no heat maps or trade-off figure; the merge does.

Imports :mod:`experiments.configs`, :mod:`experiments.runs` and, of :mod:`experiments.sweep`,
``store``, ``shards``, ``grid``, ``folder``, ``plots`` and ``population`` only.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import json
import pathlib
import shutil
import time
from typing import NamedTuple

from danceestim import files
from danceestim.experiments import runs
from danceestim.experiments.configs import SweepConfig, default_sweep_config, to_dict
from danceestim.experiments.sweep.folder import KIND, artefacts, prepare
from danceestim.experiments.sweep.grid import cell_order, grid_keys, grid_of
from danceestim.experiments.sweep.plots import make_sweep_figures
from danceestim.experiments.sweep.population import skill_figure
from danceestim.experiments.sweep.shards import SHARD_FOLDERS, Shard, share_json, share_of
from danceestim.experiments.sweep.store import (
    CELL_FIELDS,
    NN_FIELDS,
    POPULATION_FIELDS,
    RESULT_CSVS,
    cell_key,
    nn_key,
    pop_key,
    read_rows,
    row_intact,
    sealed,
)


def config_from_dict(d) -> SweepConfig:
    """The :class:`SweepConfig` that ``config.json`` holds (``to_dict`` inverted, checked by a
    round trip and ``validate()``); a RunError if it is not one of this version's."""
    def build(default, value, prefix):
        if not isinstance(value, dict):
            raise runs.RunError(f"{prefix or 'the config'} is not a section")
        names = [f.name for f in dataclasses.fields(default)]
        odd = sorted(set(value) ^ set(names))
        if odd:
            raise runs.RunError(f"unknown or missing config keys {', '.join(prefix + k for k in odd)}")
        kw = {}
        for name in names:
            cur, v = getattr(default, name), value[name]
            if dataclasses.is_dataclass(cur):
                kw[name] = build(cur, v, f"{prefix}{name}.")
            else:
                kw[name] = tuple(v) if isinstance(v, list) else v
        return dataclasses.replace(default, **kw)

    cfg = build(default_sweep_config(), d, "")
    if to_dict(cfg) != d:
        raise runs.RunError("the config does not round-trip")
    try:
        return cfg.validate()
    except (TypeError, ValueError) as exc:
        raise runs.RunError(f"invalid config: {exc}") from None


class ShardFolder(NamedTuple):
    folder: pathlib.Path
    shard: Shard
    display: str

    @property
    def name(self) -> str:
        return f"{self.display} (shard {self.shard.spec})"


def find_shards(out) -> list[pathlib.Path]:
    """The shard folders (``shard-I-of-N``) directly under ``out``, for ``--merge`` without folders."""
    return [p for p in sorted(pathlib.Path(out).glob(SHARD_FOLDERS)) if p.is_dir()]


def load_shards(folders) -> tuple[SweepConfig, list[ShardFolder]]:
    """Read and check the shards' ``run.json`` and ``config.json``: sweep shards of this
    version, one folder per shard, the same number of shards and config everywhere, none of
    the shards missing. Returns the config and the shards in shard order; else a RunError."""
    if not folders:
        raise runs.RunError("no shard folders to merge")
    found = []  # (ShardFolder, config dict)
    for f in folders:
        folder, display = pathlib.Path(f), str(f)
        if not folder.is_dir():
            raise runs.RunError(f"{display} is not a folder: no shard to merge there")
        runs.check_idle(folder, display=display, what="merge it")  # a shard still running is not read
        rec = runs.read_record(folder)
        if rec is None:
            raise runs.RunError(f"{display} holds no sweep shard (no readable {runs.RECORD_NAME})")
        if rec.get("kind") != KIND:
            raise runs.RunError(f"{display} holds a danceestim {rec.get('kind')} run, not a sweep shard")
        if rec.get("shard") is None:
            raise runs.RunError(f"{display} holds an unsharded sweep, not a shard (it was run without --shard)")
        try:
            shard = Shard.parse(rec["shard"])
        except ValueError:
            raise runs.RunError(f"{display}: its {runs.RECORD_NAME} names no valid shard ({rec['shard']!r})") from None
        made = (rec.get("danceestim"), rec.get("format"))
        if made != (runs.package_version(), runs.RUN_FORMAT):
            raise runs.RunError(f"{display} (shard {shard.spec}) was made by danceestim {made[0]} (run format "
                                f"{made[1]}); this is {runs.package_version()} (format {runs.RUN_FORMAT}): "
                                "rerun that shard")
        try:
            config = json.loads((folder / "config.json").read_text())
        except (OSError, ValueError):
            raise runs.RunError(f"{display} (shard {shard.spec}) has no readable config.json") from None
        found.append((ShardFolder(folder, shard, display), config))
    counts = {sf.shard.count for sf, _ in found}
    if len(counts) > 1:
        raise runs.RunError("the shards disagree on the number of shards: " + ", ".join(sf.name for sf, _ in found))
    first, first_config = found[0]
    flat = runs.flatten(first_config)
    for sf, config in found[1:]:
        other = runs.flatten(config)
        if other != flat:
            a, b = runs.describe_difference(flat, other)
            raise runs.RunError(f"the shards disagree on the config: {first.name} has {a}; {sf.name} has {b}")
    seen: dict[int, ShardFolder] = {}
    for sf, _ in found:
        if sf.shard.index in seen:
            raise runs.RunError(f"the shards overlap: shard {sf.shard.spec} is given twice "
                                f"({seen[sf.shard.index].display} and {sf.display})")
        if any(sf.folder.resolve() == o.folder.resolve() for o in seen.values()):
            raise runs.RunError(f"the shards overlap: {sf.display} is given twice")
        seen[sf.shard.index] = sf
    try:
        cfg = config_from_dict(first_config)
    except runs.RunError as exc:
        raise runs.RunError(f"{first.name}: config.json is not a sweep config of this version ({exc})") from None
    n = counts.pop()
    try:
        share_of(cfg, Shard(n, n))
    except ValueError as exc:
        raise runs.RunError(f"{first.name}: {exc}") from None
    missing = [Shard(i, n) for i in range(1, n + 1) if i not in seen]
    if missing:
        shares = [share_of(cfg, s) for s in missing]
        what = [f"{sum(len(grid_keys(cfg, groups=sh.groups)) for sh in shares)} of {len(grid_keys(cfg))} cells"]
        nn = [x for sh in shares for x in sh.nn_subjects]
        what += [f"the NN trade-off of {', '.join(nn)}"] if nn else []
        what += ["the population"] if any(sh.population for sh in shares) else []
        raise runs.RunError(f"shard{'s' if len(missing) > 1 else ''} {', '.join(s.spec for s in missing)} missing "
                            f"({len(missing)} of {n} shards: {', '.join(what)}): pass every shard's folder (run a "
                            f"missing one with danceestim sweep --shard {missing[0].spec} and the shards' settings)")
    return cfg, [seen[i] for i in sorted(seen)]


def _shard_table(sf: ShardFolder, name: str, fields: list[str]) -> list[dict]:
    """The rows of one shard's result file (none if it is missing), with this version's columns."""
    path = sf.folder / name
    if not path.exists():
        return []
    try:
        header, rows, _ = read_rows(path)  # a torn last line is left out (its cell is then missing)
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise runs.RunError(f"{sf.name}: cannot read {name}: {exc}") from None
    if header == [f for f in fields if f != runs.DIGEST_FIELD]:
        raise runs.RunError(f"{sf.name}: {name} has no {runs.DIGEST_FIELD} column (written by an older version, "
                            f"whose rows cannot be checked): rerun that shard with --fresh")
    if header != fields:
        raise runs.RunError(f"{sf.name}: {name} has other columns than this version writes")
    return rows


def _check_intact(sf: ShardFolder, name: str, fields: list[str], i: int, row: dict, label: str) -> None:
    """Row ``i`` of a shard's ``name`` holds the values it was written with (its digest)."""
    if not row_intact(row, fields):
        raise runs.RunError(f"{sf.name}: {name} line {i + 2} ({label}) was changed after the shard wrote it (its "
                            f"values do not match its {runs.DIGEST_FIELD}): rerun that shard with --fresh")


def _shard_rows(sf: ShardFolder, name: str, fields: list[str], fp: str, key, expect: set, what: str) -> dict:
    """The rows of one shard's result file by key: each must carry the shard's fingerprint and
    the digest of its values, belong to its share (``expect``), and every key of the share must
    be there."""
    got: dict[tuple, dict] = {}
    for i, r in enumerate(_shard_table(sf, name, fields)):
        try:
            k = key(r)
            ok = r.get("fingerprint") == runs.row_fingerprint(fp, k)
        except (KeyError, TypeError, ValueError):
            k, ok = None, False
        if not ok:
            raise runs.RunError(f"{sf.name}: {name} has rows without this shard's fingerprint (made by another run, "
                                f"shard or version)")
        _check_intact(sf, name, fields, i, r, f"{what} {k}")
        if k not in expect:
            raise runs.RunError(f"{sf.name}: {name} holds {what} {k} outside the shard's share: the shards overlap")
        if k in got:
            raise runs.RunError(f"{sf.name}: {name} holds {what} {k} twice")
        got[k] = r
    lacking = len(expect) - len(got)
    if lacking:
        raise runs.RunError(f"{sf.name} is incomplete: {lacking} of its {len(expect)} {what}s missing from {name}; "
                            f"finish it first (rerun its command: it resumes)")
    return got


def _merged_rows(cfg: SweepConfig, shards: list[ShardFolder]) -> tuple[dict, dict, list]:
    """Every cell, NN trade-off row and population row of the shards, checked (see :func:`_shard_rows`)."""
    cells, nn, pop = {}, {}, []
    kappas = [float(k) for k in cfg.kappa]
    for sf in shards:
        share, arts = share_of(cfg, sf.shard), artefacts(cfg, sf.shard)
        if runs.read_record(sf.folder).get("grid") != grid_of(cfg):
            raise runs.RunError(f"{sf.name}: its {runs.RECORD_NAME} records another grid than its config.json")
        cells.update(_shard_rows(sf, "cells.csv", CELL_FIELDS, arts["cells.csv"].fingerprint, cell_key,
                                 set(grid_keys(cfg, groups=share.groups)), "cell"))
        if share.nn_subjects:
            nn.update(_shard_rows(sf, "nn_tradeoff.csv", NN_FIELDS, arts["nn_tradeoff.csv"].fingerprint, nn_key,
                                  {(s, k) for s in share.nn_subjects for k in kappas}, "NN trade-off row"))
        if share.population:
            pop = _population_rows(sf, cfg, arts["population.csv"])
    return cells, nn, pop


def _population_rows(sf: ShardFolder, cfg: SweepConfig, art: runs.Artefact) -> list[dict]:
    """The population's rows (written whole by the shard that owns it), checked."""
    path = sf.folder / "population.csv"
    if not path.exists():
        raise runs.RunError(f"{sf.name} is incomplete: population.csv missing; finish it first (rerun its command: "
                            f"it resumes)")
    rows = _shard_table(sf, "population.csv", POPULATION_FIELDS)
    for i, r in enumerate(rows):
        try:
            ok = r.get("fingerprint") == runs.row_fingerprint(art.fingerprint, pop_key(r))
        except (KeyError, TypeError, ValueError):
            ok = False
        if not ok:
            raise runs.RunError(f"{sf.name}: population.csv has rows without this shard's fingerprint (made by "
                                f"another run, shard or version)")
        _check_intact(sf, "population.csv", POPULATION_FIELDS, i, r, f"subject {r.get('subject')}")
    if len(rows) != cfg.population:
        raise runs.RunError(f"{sf.name} is incomplete: population.csv has {len(rows)} of {cfg.population} subjects; "
                            f"finish it first (rerun its command: it resumes)")
    return rows


def merge_shards(folders, out, *, progress: bool = False, fresh: bool = False) -> dict:
    """Join finished shards (their folders) into ``out``: what one unsharded run of their
    config writes there (see the module docstring). Every check runs before ``out`` is
    touched: no shard is still being written (its ``run.lock``), every row carries its shard's
    fingerprint and the digest of its values (an edited row is refused, named), and ``out``
    is neither a shard's folder nor inside one (the shards under ``out``, the default layout,
    are fine). ``out`` is then claimed like a sweep's folder (lock, stale results refused,
    ``fresh``). Returns the contents of ``summary.json``; errors are RunErrors (one line)."""
    cfg, shards = load_shards(folders)
    for sf in shards:
        if runs.same_path(out, sf.folder):
            raise runs.RunError(f"--out {out} is the folder of {sf.name}: merge into another folder")
        if runs.inside(out, sf.folder):
            raise runs.RunError(f"--out {out} is inside the folder of {sf.name}: merge into another folder")
    rows = _merged_rows(cfg, shards)
    work = functools.partial(_write_merged, shards=shards, rows=rows)
    return runs.run_in_folder(cfg, out, prepare, work, progress=progress, fresh=fresh)


def _copy_dances(out: pathlib.Path, arts: dict, shards: list[ShardFolder]) -> None:
    """The shards' simulated dances (all the same: the shard is not part of their fingerprint)
    into ``out``, so that the merged folder resumes like an unsharded run's."""
    for name in ("train.npz", "test.npz"):
        fp = arts[name].fingerprint
        if (out / name).exists() and runs.dataset_fingerprint(out / name) == fp:
            continue
        for sf in shards:
            src = sf.folder / name
            if src.exists() and runs.dataset_fingerprint(src) == fp:
                with open(src, "rb") as fh_in, files.atomic_open(out / name, "wb") as fh_out:
                    shutil.copyfileobj(fh_in, fh_out)
                break


def _write_merged(cfg: SweepConfig, out: pathlib.Path, arts: dict, progress: bool, *, shards: list[ShardFolder],
                  rows: tuple) -> dict:
    t_start = time.perf_counter()
    cells, nn, pop = rows
    _copy_dances(out, arts, shards)
    order = cell_order(cfg)
    refp = lambda r, fp, key: {**r, "fingerprint": runs.row_fingerprint(fp, key(r))}  # noqa: E731
    fp = arts["cells.csv"].fingerprint
    merged = [refp(cells[k], fp, cell_key) for k in sorted(cells, key=order.__getitem__)]
    files.write_csv(out / "cells.csv", sealed(merged, CELL_FIELDS), CELL_FIELDS)
    fp = arts["nn_tradeoff.csv"].fingerprint
    files.write_csv(out / "nn_tradeoff.csv", sealed([refp(nn[(s, float(k))], fp, nn_key) for s in cfg.sim.subjects
                                                     for k in cfg.kappa], NN_FIELDS), NN_FIELDS)
    summary = {"cells": len(order), "cells_done": len(cells), "groups": len(cfg.groups()),
               "merged_from": [{"folder": sf.display, "shard": sf.shard.spec, **share_json(share_of(cfg, sf.shard))}
                               for sf in shards]}
    if cfg.population > 0:
        fp = arts["population.csv"].fingerprint
        pop = sealed([refp(r, fp, pop_key) for r in pop], POPULATION_FIELDS)
        files.write_csv(out / "population.csv", pop, POPULATION_FIELDS)
        summary["population"] = skill_figure(out, pop)
    make_sweep_figures(cfg, out)
    summary["parquet"] = runs.write_parquet_copies(out, RESULT_CSVS)
    summary["total_s"] = time.perf_counter() - t_start
    files.write_json(out / "summary.json", summary)
    return summary
