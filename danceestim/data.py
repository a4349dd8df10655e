"""The dataset type: recorded dances (6-axis force/torque plus step labels).

Produced by the simulator (``sim.simulate``) or by a real robot's logs; consumed by the
estimators without any dependency on mujoco.

Files (:func:`save_npz` / :func:`load_npz`) are npz archives: one JSON ``header`` member
(``version``, ``kind`` and the object's fields) plus plain numeric arrays. Every way a file can
be bad ends in one :class:`~danceestim.errors.FormatError` (a ``ValueError``) naming the file
and the problem; a missing file is a :class:`~danceestim.errors.MissingFileError` (both a
``FormatError`` and a ``FileNotFoundError``). Object arrays (pickles) are refused.
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import os
import zipfile
from typing import NamedTuple

import numpy as np
from numpy.lib import format as npy_format

from danceestim.errors import FormatError, MissingFileError
from danceestim.files import atomic_open
from danceestim.knowledge import Step, check_sequence, successors
from danceestim.validation import as_array, check_float_dtype, check_int, check_int_array, check_real, int_ids

__all__ = [
    "Dataset", "Transitions", "FORMAT_VERSION", "CHANNELS", "KINDS", "FormatError", "MissingFileError",
    "save_npz", "load_npz", "check_table",
]

FORMAT_VERSION = 2  # 2: optional closed-loop arrays (decisions, executed, peak_force, detected); 1 still loads
READABLE_VERSIONS = (1, 2)  # dataset files Dataset.load reads (version 1: open loop only, no closed-loop arrays)
CHANNELS = ("Fx", "Fy", "Fz", "Mx", "My", "Mz")
KINDS = ("dataset", "estimator", "decider")
"""The kinds of file :func:`save_npz` writes (the header's ``kind``)."""

DATASET_ARRAYS = ("forces", "n_samples", "steps", "boundaries", "subject", "trial")
CLOSED_LOOP_ARRAYS = ("decisions", "executed", "peak_force", "detected")
_ZIP_MAGIC = (b"PK\x03\x04", b"PK\x05\x06")  # a local file header / an empty archive
_MAX_HEADER = 10_000_000  # bytes of JSON header we are willing to parse


# ----------------------------------------------------------------------------- files
class _Fields(dict):
    """A dict whose missing keys are a :class:`FormatError` naming the file (not a KeyError)."""

    def __init__(self, data, missing: str):
        super().__init__(data)
        self._missing = missing

    def __missing__(self, key):
        raise FormatError(f"{self._missing} {key!r}")


def save_npz(path, header: dict, arrays: dict, *, kind: str | None = None, compressed: bool = False) -> None:
    """Write ``arrays`` plus a JSON ``header`` to ``path`` atomically (see
    :mod:`danceestim.files`): an interrupted or failed save never leaves a half-written file
    or a temp file behind. The header is serialised first, so a non-JSON value fails before
    anything is written.

    Args:
        kind: the kind of file (one of :data:`KINDS`), stored as the header's ``kind`` and
            checked by :func:`load_npz`; ``None`` keeps ``header["kind"]`` if it has one (a
            file without a kind is accepted on load by the version-1 rule there).
        compressed: deflate the members.
    """
    if not isinstance(header, dict):
        raise TypeError(f"header must be a dict, got {type(header).__name__}")
    if not isinstance(arrays, dict):
        raise TypeError(f"arrays must be a dict, got {type(arrays).__name__}")
    header = dict(header)
    kind = header.get("kind") if kind is None else kind
    if kind is not None:
        if kind not in KINDS:
            raise ValueError(f"kind must be one of {', '.join(KINDS)}, got {kind!r}")
        header["kind"] = kind
    out = {}
    for name, a in arrays.items():
        if not isinstance(name, str) or not name.isidentifier() or name == "header":
            raise ValueError(f"array member names must be identifiers other than 'header', got {name!r}")
        a = as_array(f"arrays[{name!r}]", a)
        if a.dtype.hasobject:
            raise TypeError(f"arrays[{name!r}] holds Python objects; only numeric/string arrays can be saved")
        out[name] = a
    try:
        text = json.dumps(header)
    except (TypeError, ValueError, RecursionError) as exc:
        raise TypeError(f"{path}: the header is not JSON-serialisable: {exc}") from None
    with atomic_open(path, "wb") as fh:
        (np.savez_compressed if compressed else np.savez)(fh, header=np.asarray(text), **out)


def _parse_npy(data: bytes, where: str) -> np.ndarray:
    """One ``.npy`` member's bytes -> array, without ever unpickling or over-allocating."""
    bio = io.BytesIO(data)
    try:
        version = npy_format.read_magic(bio)
        if version == (1, 0):
            shape, fortran, dtype = npy_format.read_array_header_1_0(bio)
        elif version == (2, 0):
            shape, fortran, dtype = npy_format.read_array_header_2_0(bio)
        else:
            raise FormatError(f"{where} uses .npy format version {version}, which this reader does not support")
    except FormatError:
        raise
    except Exception as exc:  # noqa: BLE001 -- any parse failure of foreign bytes is a format error
        raise FormatError(f"{where} is not a valid .npy array ({type(exc).__name__}: {exc})") from exc
    if dtype.hasobject:
        raise FormatError(
            f"{where} holds Python objects (a pickled payload); object arrays are refused "
            "(files are read with allow_pickle=False)"
        )
    offset = bio.tell()
    count = math.prod(shape)
    expected = count * dtype.itemsize
    if len(data) - offset != expected:
        what = "truncated" if len(data) - offset < expected else "followed by extra bytes"
        raise FormatError(f"{where} is {what}: its header promises {expected} data bytes, found {len(data) - offset}")
    arr = np.frombuffer(data, dtype=dtype, count=count, offset=offset)
    return arr.reshape(shape, order="F" if fortran else "C").copy()


def _read_members(path, what: str) -> dict[str, np.ndarray]:
    try:
        fh = open(path, "rb")
    except FileNotFoundError:
        raise MissingFileError(f"{path}: no such {what} file", path) from None
    except IsADirectoryError:
        raise FormatError(f"{path}: is a directory, not a {what} file") from None
    except (OSError, TypeError, ValueError) as exc:
        raise FormatError(f"{path}: cannot open the {what} file: {exc}") from exc
    with fh:
        try:
            size = os.fstat(fh.fileno()).st_size
            magic = fh.read(4)
            fh.seek(0)
        except OSError as exc:
            raise FormatError(f"{path}: cannot read the {what} file: {exc}") from exc
        if size == 0:
            raise FormatError(f"{path}: the {what} file is empty")
        if magic not in _ZIP_MAGIC:
            hint = " (a single .npy array?)" if magic == npy_format.MAGIC_PREFIX[:4] else ""
            raise FormatError(f"{path}: not an npz (zip) archive{hint}; is it a {what} file?")
        try:
            with zipfile.ZipFile(fh) as zf:
                infos = zf.infolist()
                names = [i.filename for i in infos]
                dup = sorted({n for n in names if names.count(n) > 1})
                if dup:
                    raise FormatError(f"{path}: the archive has duplicate members {dup}")
                raw = {}
                for info in infos:
                    if info.compress_size > size:
                        raise FormatError(
                            f"{path}: member {info.filename!r} claims {info.compress_size} bytes, more than the "
                            f"whole file ({size}); the {what} file is corrupted"
                        )
                    if not info.filename.endswith(".npy"):
                        raise FormatError(f"{path}: unexpected member {info.filename!r} (not a .npy array)")
                    raw[info.filename[:-4]] = zf.read(info)  # checks the CRC
        except FormatError:
            raise
        except Exception as exc:  # noqa: BLE001 -- BadZipFile, zlib.error, EOFError, OSError, ...
            raise FormatError(
                f"{path}: the {what} file is truncated or corrupted ({type(exc).__name__}: {exc})"
            ) from exc
    return {name: _parse_npy(data, f"{path}: member {name!r}") for name, data in raw.items()}


def load_npz(path, version: int | tuple[int, ...], what: str, *, required=()) -> tuple[dict, dict]:
    """``(header, arrays)`` from :func:`save_npz`.

    Checks, each failing with a :class:`FormatError` that names ``path``: the file is a
    readable, uncorrupted npz archive; it has a ``header`` member holding a JSON object; the
    header's ``version`` is the integer ``version``; its ``kind`` (if present) is ``what``; the
    ``required`` array members exist; no member holds Python objects. Files without a ``kind``
    (written before kinds were stored) are accepted when their version matches; a file of the
    wrong kind then fails on its missing members. A missing file is a :class:`MissingFileError`.

    Looking up an absent header field or array in the returned dicts is also a
    :class:`FormatError` naming the file (never a ``KeyError``).
    """
    members = _read_members(path, what)
    if "header" not in members:
        raise FormatError(f"{path}: no 'header' member; not a {what} file written by danceestim")
    h = members.pop("header")
    if h.ndim != 0 or h.dtype.kind != "U":
        raise FormatError(f"{path}: the header member must be a text scalar, got {h.dtype} of shape {h.shape}")
    text = str(h[()])
    if len(text) > _MAX_HEADER:
        raise FormatError(f"{path}: the header is implausibly long ({len(text)} characters)")
    try:
        header = json.loads(text)
    except (ValueError, RecursionError) as exc:
        raise FormatError(f"{path}: the header is not valid JSON ({exc})") from None
    if not isinstance(header, dict):
        raise FormatError(f"{path}: the header must be a JSON object, got {type(header).__name__}")
    kind = header.get("kind")
    if "kind" in header and not isinstance(kind, str):
        raise FormatError(f"{path}: the header's kind must be a string, got {kind!r}")
    if kind is not None and kind != what:
        raise FormatError(f"{path}: this is a {kind} file, not a {what} file")
    if "version" not in header:
        raise FormatError(f"{path}: the header has no format version")
    v = header["version"]
    if isinstance(v, bool) or not isinstance(v, int):
        raise FormatError(f"{path}: the format version must be an integer, got {v!r}")
    versions = version if isinstance(version, tuple) else (version,)
    if v not in versions:
        want = " or ".join(str(x) for x in versions)
        raise FormatError(f"{path}: {what} format version {v} is not {want}")
    missing = [k for k in required if k not in members]
    if missing:
        raise FormatError(
            f"{path}: the {what} file has no array(s) {', '.join(missing)} "
            f"(found: {', '.join(sorted(members)) or 'none'}; is it a different kind of file?)"
        )
    return (_Fields(header, f"{path}: the {what} header has no field"),
            _Fields(members, f"{path}: the {what} file has no array"))


class Transitions(NamedTuple):
    """One row per step transition in a dataset (all arrays ``[B]``)."""

    rollout: np.ndarray  # which dance
    index: np.ndarray  # transition number within the dance (0 = first -> second step)
    prev: np.ndarray  # previous step (Step value)
    next: np.ndarray  # next step (Step value)
    boundary: np.ndarray  # sample index of the step boundary
    subject: np.ndarray
    trial: np.ndarray

    def __len__(self) -> int:  # rows, not fields
        return len(self.rollout)

    def select(self, mask) -> "Transitions":
        return Transitions(*(a[mask] for a in self))


# NamedTuple's _make (behind _replace) checks len() against the 7 fields, but len() counts rows.
Transitions._make = classmethod(lambda cls, iterable: cls(*iterable))


def check_table(table, dataset: "Dataset | None" = None, name: str = "table") -> Transitions:
    """``table`` must be a :class:`Transitions` of equal-length 1-d integer fields, steps in
    0..4 and (given ``dataset``) rollouts among its dances. Returns it with host arrays."""
    if not isinstance(table, Transitions):
        raise TypeError(f"{name} must be a Transitions (from Dataset.transitions()), got {type(table).__name__}")
    fields = {f: int_ids(f"{name}.{f}", getattr(table, f), ndim=1) for f in Transitions._fields}
    lengths = {f: len(a) for f, a in fields.items()}
    if len(set(lengths.values())) > 1:
        raise ValueError(f"{name}: every field must have the same length, got {lengths}")
    for f in ("prev", "next"):
        check_int_array(f"{name}.{f}", fields[f], lo=0, hi=len(Step) - 1)
    if dataset is not None and len(fields["rollout"]):
        if dataset.n_rollouts == 0:
            raise ValueError(f"{name}.rollout refers to dances, but the dataset has none")
        check_int_array(f"{name}.rollout", fields["rollout"], lo=0, hi=dataset.n_rollouts - 1)
    return Transitions(**fields)


def _allowed() -> np.ndarray:
    a = np.zeros((len(Step), len(Step)), bool)
    for s in Step:
        for n in successors(s):
            a[s, n] = True
    return a


_ALLOWED = _allowed()


@dataclasses.dataclass(frozen=True)
class Dataset:
    """Dances recorded at ``rate_hz``, padded to a common length.

    Attributes:
        forces: ``[R, S, 6]`` float32 (or float64) F/T samples (Fx, Fy, Fz in N; Mx, My, Mz in
            N m); all finite.
        n_samples: ``[R]`` valid samples per dance (``0..S``).
        steps: ``[R, K]`` step sequence per dance (Step values, then ``-1`` padding only).
        boundaries: ``[R, K + 1]`` sample index where step ``k`` starts (entry ``K`` where the
            last one ends); ``-1`` padding.
        subject: ``[R]`` subject index into ``subject_names``.
        trial: ``[R]`` trial number.
        rate_hz: sample rate of ``forces`` (finite, positive).
        subject_names: names of the subjects (non-empty, unique, non-empty strings).
        seed: the seed the data was generated from (or -1).
        meta: free-form JSON-serialisable metadata (a dict).
        decisions, executed, peak_force, detected: closed loop (``sim.simulate(...,
            estimator=...)``) only, all four or none (``None`` for open-loop and real
            recordings): ``decisions [R, K - 1]`` the robot's decision at the transition into
            step ``k + 1`` (a Step value, -1 STOP, -2 never reached); ``executed [R, K]`` the
            step the robot executed in each of the leader's steps (-1 where it stood);
            ``peak_force [R, K - 1]`` float, the peak ``|F_xy|`` (N) of the interaction in the
            step after each transition (NaN where never reached or padding); ``detected
            [R, K - 1]`` the sample at which the robot found the step after transition ``k``
            wrong (recover mode), -1 if never. Padding entries are -2 / -1 / NaN / -1.

    The constructor checks all of this (a ``TypeError`` for the wrong kind of value -- float
    or bool ids, complex or integer forces, a string rate; a ``ValueError`` for a bad value),
    naming the field and, where it applies, the dance. Integer fields must have an integer
    dtype (floats are refused even when integral); ``forces`` must be float32 or float64.
    """

    forces: np.ndarray
    n_samples: np.ndarray
    steps: np.ndarray
    boundaries: np.ndarray
    subject: np.ndarray
    trial: np.ndarray
    rate_hz: float
    subject_names: tuple[str, ...]
    seed: int = -1
    meta: dict = dataclasses.field(default_factory=dict)
    decisions: np.ndarray | None = None
    executed: np.ndarray | None = None
    peak_force: np.ndarray | None = None
    detected: np.ndarray | None = None

    def __post_init__(self):
        def put(name, value):
            object.__setattr__(self, name, value)

        # scalars and names first: the arrays' checks use them
        put("rate_hz", check_real("rate_hz", self.rate_hz, lo=0.0, lo_open=True))
        put("seed", check_int("seed", self.seed))
        names = self.subject_names
        if isinstance(names, (str, bytes)) or not isinstance(names, (list, tuple, np.ndarray)):
            raise TypeError(f"subject_names must be a tuple of strings, got {type(names).__name__}")
        names = tuple(names)
        if not names:
            raise ValueError("subject_names must name at least one subject, got ()")
        bad = [n for n in names if not isinstance(n, str)]
        if bad:
            raise TypeError(f"subject_names must be strings, got {bad[0]!r} ({type(bad[0]).__name__})")
        names = tuple(str(n) for n in names)
        if any(not n for n in names):
            raise ValueError(f"subject_names must be non-empty strings, got {names}")
        if len(set(names)) != len(names):
            dup = sorted({n for n in names if names.count(n) > 1})
            raise ValueError(f"subject_names must be unique, got duplicates {dup}")
        put("subject_names", names)
        if not isinstance(self.meta, dict):
            raise TypeError(f"meta must be a dict, got {type(self.meta).__name__}")
        try:
            json.dumps(self.meta)
        except (TypeError, ValueError, RecursionError) as exc:
            raise TypeError(f"meta must be JSON-serialisable (it is saved as JSON): {exc}") from None

        f = as_array("forces", self.forces)
        check_float_dtype("forces", f)
        if f.ndim != 3 or f.shape[-1] != len(CHANNELS):
            raise ValueError(f"forces must have shape [R, S, 6], got {f.shape}")
        r, s_max = f.shape[:2]
        finite = np.isfinite(f).all(axis=(1, 2))
        if not finite.all():
            i = int(np.argmin(finite))
            raise ValueError(f"forces of dance {i} contain NaN/inf values ({int(np.sum(~finite))} dance(s) affected)")
        put("forces", f)

        n_samples = int_ids("n_samples", self.n_samples, lo=0, hi=s_max)
        subject = int_ids("subject", self.subject, lo=0, hi=len(names) - 1)
        trial = int_ids("trial", self.trial)
        for name, a in (("n_samples", n_samples), ("subject", subject), ("trial", trial)):
            if a.shape != (r,):
                raise ValueError(f"{name} must have shape [{r}], got {a.shape}")
        steps = int_ids("steps", self.steps, lo=-1, hi=len(Step) - 1)
        if steps.ndim != 2 or steps.shape[0] != r:
            raise ValueError(f"steps must have shape [{r}, K], got {steps.shape}")
        bounds = int_ids("boundaries", self.boundaries)
        k = steps.shape[1]
        if bounds.shape != (r, k + 1):
            raise ValueError(f"boundaries must have shape [{r}, K + 1 = {k + 1}], got {bounds.shape}")
        for name, a in (("n_samples", n_samples), ("subject", subject), ("trial", trial),
                        ("steps", steps), ("boundaries", bounds)):
            put(name, a)
        self._check_closed_loop(put, r, k)
        if r == 0:
            return

        # steps: valid Step values, then -1 padding only; every pair a waltz transition
        valid = steps >= 0
        gap = np.any(valid[:, 1:] & ~valid[:, :-1], axis=1)
        if gap.any():
            i = int(np.argmax(gap))
            raise ValueError(f"steps of dance {i}: -1 padding must come after the last step, got {steps[i].tolist()}")
        n = valid.sum(1)
        if np.any(n < 2):
            i = int(np.argmax(n < 2))
            raise ValueError(f"steps of dance {i}: a step sequence needs at least 2 steps, got {int(n[i])}")
        pair = valid[:, 1:] & ~_ALLOWED[np.maximum(steps[:, :-1], 0), np.maximum(steps[:, 1:], 0)]
        if pair.any():
            i = int(np.argmax(pair.any(1)))
            try:
                check_sequence([int(x) for x in steps[i, : n[i]]])
            except ValueError as exc:
                raise ValueError(f"steps of dance {i}: {exc}") from None

        # boundaries: inside 0..n_samples and strictly increasing over the n + 1 used entries
        j = np.arange(k + 1)
        used = j[None, :] <= n[:, None]
        outside = used & ((bounds < 0) | (bounds > n_samples[:, None]))
        not_inc = (j[None, :-1] < n[:, None]) & (np.diff(bounds, axis=1) <= 0)
        bad = outside.any(1) | not_inc.any(1)
        if bad.any():
            i = int(np.argmax(bad))
            raise ValueError(
                f"boundaries of dance {i} must increase inside its samples 0..n_samples={int(n_samples[i])}, "
                f"got {bounds[i, : n[i] + 1].tolist()}"
            )

    def _check_closed_loop(self, put, r: int, k: int) -> None:
        given = [getattr(self, f) is not None for f in CLOSED_LOOP_ARRAYS]
        if not any(given):
            return
        if not all(given):
            missing = [f for f, g in zip(CLOSED_LOOP_ARRAYS, given) if not g]
            raise ValueError(f"closed-loop fields come together ({', '.join(CLOSED_LOOP_ARRAYS)}); missing {missing}")
        k1 = max(k - 1, 0)
        spec = {"decisions": (-2, len(Step) - 1, (r, k1)), "executed": (-1, len(Step) - 1, (r, k)),
                "detected": (-1, None, (r, k1))}
        for name, (lo, hi, shape) in spec.items():
            a = int_ids(name, getattr(self, name), lo=lo, hi=hi)
            if a.shape != shape:
                raise ValueError(f"{name} must have shape [{shape[0]}, {shape[1]}], got {a.shape}")
            put(name, a)
        pf = as_array("peak_force", self.peak_force)
        check_float_dtype("peak_force", pf)
        if pf.shape != (r, k1):
            raise ValueError(f"peak_force must have shape [{r}, {k1}], got {pf.shape}")
        if np.any(np.isinf(pf)) or np.any(pf < 0):
            raise ValueError("peak_force must be >= 0 and finite (NaN where not evaluated)")
        put("peak_force", pf)

    @property
    def closed_loop(self) -> bool:
        """Whether this dataset has the closed loop's fields."""
        return self.decisions is not None

    @property
    def n_rollouts(self) -> int:
        return int(np.shape(self.forces)[0])

    def transitions(self) -> Transitions:
        """Every step transition of every dance, in dance order."""
        rows = []
        for i in range(self.n_rollouts):
            seq = [int(s) for s in self.steps[i] if s >= 0]
            for k in range(len(seq) - 1):
                rows.append((i, k, seq[k], seq[k + 1], int(self.boundaries[i][k + 1]), int(self.subject[i]),
                             int(self.trial[i])))
        arr = np.asarray(rows, np.int64).reshape(-1, 7)
        return Transitions(*(arr[:, j].astype(np.int32) for j in range(7)))

    def select(self, rollouts) -> "Dataset":
        """A dataset with only the given dance indices (or boolean mask)."""
        n = self.n_rollouts
        r = as_array("rollouts", rollouts)
        if r.dtype == bool:
            if r.shape != (n,):
                raise ValueError(f"a boolean rollouts mask must have shape [{n}] (one entry a dance), got {r.shape}")
        elif r.size == 0:
            r = r.astype(np.int64)
        elif r.dtype.kind not in "iu":
            raise TypeError(f"rollouts must be dance indices (integers) or a boolean mask, got dtype {r.dtype}")
        elif r.ndim > 1:
            raise ValueError(f"rollouts must be a 1-d array of dance indices, got shape {r.shape}")
        elif np.any((r < -n) | (r >= n)):
            bad = np.unique(r[(r < -n) | (r >= n)])[:5].tolist()
            raise ValueError(f"rollouts {bad} out of range: the dataset has {n} dances (indices 0..{n - 1})")
        idx = np.arange(n)[r]
        closed = {f: getattr(self, f)[idx] for f in CLOSED_LOOP_ARRAYS if getattr(self, f) is not None}
        return dataclasses.replace(
            self,
            forces=self.forces[idx], n_samples=self.n_samples[idx], steps=self.steps[idx],
            boundaries=self.boundaries[idx], subject=self.subject[idx], trial=self.trial[idx], **closed,
        )

    def save(self, path) -> None:
        header = dict(version=FORMAT_VERSION, rate_hz=float(self.rate_hz), subject_names=list(self.subject_names),
                      seed=int(self.seed), meta=self.meta)
        arrays = dict(forces=self.forces, n_samples=self.n_samples, steps=self.steps, boundaries=self.boundaries,
                      subject=self.subject, trial=self.trial)
        if self.closed_loop:
            arrays.update({f: getattr(self, f) for f in CLOSED_LOOP_ARRAYS})
        save_npz(path, header, arrays, kind="dataset", compressed=True)

    @classmethod
    def load(cls, path) -> "Dataset":
        """Read a file written by :meth:`save`; anything wrong with it (including arrays that
        do not make a valid dataset) is a :class:`FormatError` naming the file. Version-1
        files (before the closed-loop arrays) load as open-loop datasets."""
        header, z = load_npz(path, READABLE_VERSIONS, "dataset", required=DATASET_ARRAYS)
        present = [f for f in CLOSED_LOOP_ARRAYS if f in z]
        if header["version"] < 2 and present:
            raise FormatError(f"{path}: a version-1 dataset file cannot hold closed-loop arrays ({', '.join(present)})")
        closed = {f: z[f] for f in present}
        names = header["subject_names"]
        if not isinstance(names, list):
            raise FormatError(f"{path}: the dataset header's subject_names must be a list, got {type(names).__name__}")
        try:
            return cls(
                forces=z["forces"], n_samples=z["n_samples"], steps=z["steps"], boundaries=z["boundaries"],
                subject=z["subject"], trial=z["trial"], rate_hz=header["rate_hz"],
                subject_names=tuple(names), seed=header["seed"], meta=header["meta"], **closed,
            )
        except FormatError:
            raise
        except (TypeError, ValueError) as exc:
            raise FormatError(f"{path}: not a valid dataset: {exc}") from exc
