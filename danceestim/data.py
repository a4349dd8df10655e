"""The dataset type: recorded dances (6-axis force/torque plus step labels).

Produced by the simulator (``sim.simulate``) or by a real robot's logs; consumed by the
estimators without any dependency on mujoco.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
from typing import NamedTuple

import numpy as np

from danceestim.files import atomic_open
from danceestim.knowledge import check_sequence

__all__ = ["Dataset", "Transitions", "FORMAT_VERSION", "CHANNELS", "save_npz", "load_npz"]

FORMAT_VERSION = 1
CHANNELS = ("Fx", "Fy", "Fz", "Mx", "My", "Mz")


def save_npz(path, header: dict, arrays: dict, *, compressed: bool = False) -> None:
    """Write ``arrays`` plus a JSON ``header`` to ``path`` atomically (see
    :mod:`danceestim.files`): an interrupted or failed save never leaves a half-written file
    or a temp file behind. The header is serialised first, so a non-JSON value fails before
    anything is written."""
    text = json.dumps(header)
    with atomic_open(path, "wb") as fh:
        (np.savez_compressed if compressed else np.savez)(fh, header=np.asarray(text), **arrays)


def load_npz(path, version: int, what: str):
    """``(header, arrays)`` from :func:`save_npz`; a different format version is an error."""
    with np.load(path, allow_pickle=False) as z:
        header = json.loads(str(z["header"]))
        if header.get("version") != version:
            raise ValueError(f"{path}: {what} format version {header.get('version')} is not {version}")
        return header, {k: z[k] for k in z.files if k != "header"}


class Transitions(NamedTuple):
    """One row per step transition in a dataset (all arrays ``[B]``)."""

    rollout: np.ndarray  # which dance
    index: np.ndarray  # transition number within the dance (0 = first -> second step)
    prev: np.ndarray  # previous step (Step value)
    next: np.ndarray  # next step (Step value)
    boundary: np.ndarray  # sample index of the step boundary
    subject: np.ndarray
    trial: np.ndarray

    def __len__(self) -> int:
        return len(self.rollout)

    def select(self, mask) -> "Transitions":
        return Transitions(*(a[mask] for a in self))


@dataclasses.dataclass(frozen=True)
class Dataset:
    """Dances recorded at ``rate_hz``, padded to a common length.

    Attributes:
        forces: ``[R, S, 6]`` float32 F/T samples (Fx, Fy, Fz in N; Mx, My, Mz in N m).
        n_samples: ``[R]`` valid samples per dance.
        steps: ``[R, K]`` step sequence per dance (Step values, ``-1`` padding).
        boundaries: ``[R, K + 1]`` sample index where step ``k`` starts (entry ``K`` where the
            last one ends); ``-1`` padding.
        subject: ``[R]`` subject index into ``subject_names``.
        trial: ``[R]`` trial number.
        rate_hz: sample rate of ``forces``.
        subject_names: names of the subjects.
        seed: the seed the data was generated from (or -1).
        meta: free-form JSON-serialisable metadata.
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

    def __post_init__(self):
        f = np.asarray(self.forces)
        if f.ndim != 3 or f.shape[-1] != len(CHANNELS):
            raise ValueError(f"forces must have shape [R, S, 6], got {f.shape}")
        r = f.shape[0]
        for name in ("n_samples", "subject", "trial"):
            if np.shape(getattr(self, name)) != (r,):
                raise ValueError(f"{name} must have shape [{r}], got {np.shape(getattr(self, name))}")
        if np.ndim(self.steps) != 2 or np.shape(self.steps)[0] != r:
            raise ValueError(f"steps must have shape [{r}, K], got {np.shape(self.steps)}")
        if np.shape(self.boundaries) != (r, np.shape(self.steps)[1] + 1):
            raise ValueError(f"boundaries must have shape [{r}, K + 1], got {np.shape(self.boundaries)}")
        if not self.rate_hz > 0:
            raise ValueError(f"rate_hz must be positive, got {self.rate_hz}")
        if np.any(np.asarray(self.n_samples) > f.shape[1]):
            raise ValueError("n_samples exceeds the padded length of forces")
        for i in range(r):
            n = int(np.sum(np.asarray(self.steps[i]) >= 0))
            check_sequence(list(np.asarray(self.steps[i][:n])))
            b = np.asarray(self.boundaries[i][: n + 1])
            if np.any(np.diff(b) <= 0) or b[0] < 0 or b[-1] > self.n_samples[i]:
                raise ValueError(f"dance {i}: step boundaries must increase inside its samples")

    @property
    def n_rollouts(self) -> int:
        return int(np.shape(self.forces)[0])

    def transitions(self) -> Transitions:
        """Every step transition of every dance, in dance order."""
        rows = []
        for i in range(self.n_rollouts):
            seq = [int(s) for s in self.steps[i] if s >= 0]
            for k in range(len(seq) - 1):
                rows.append((i, k, seq[k], seq[k + 1], int(self.boundaries[i][k + 1]), int(self.subject[i]), int(self.trial[i])))
        arr = np.asarray(rows, np.int64).reshape(-1, 7)
        return Transitions(*(arr[:, j].astype(np.int32) for j in range(7)))

    def select(self, rollouts) -> "Dataset":
        """A dataset with only the given dance indices (or boolean mask)."""
        idx = np.arange(self.n_rollouts)[rollouts]
        return dataclasses.replace(
            self,
            forces=self.forces[idx], n_samples=self.n_samples[idx], steps=self.steps[idx],
            boundaries=self.boundaries[idx], subject=self.subject[idx], trial=self.trial[idx],
        )

    def save(self, path) -> None:
        header = dict(version=FORMAT_VERSION, rate_hz=float(self.rate_hz), subject_names=list(self.subject_names),
                      seed=int(self.seed), meta=self.meta)
        arrays = dict(forces=self.forces, n_samples=self.n_samples, steps=self.steps, boundaries=self.boundaries,
                      subject=self.subject, trial=self.trial)
        save_npz(path, header, arrays, compressed=True)

    @classmethod
    def load(cls, path) -> "Dataset":
        header, z = load_npz(path, FORMAT_VERSION, "dataset")
        return cls(
            forces=z["forces"], n_samples=z["n_samples"], steps=z["steps"], boundaries=z["boundaries"],
            subject=z["subject"], trial=z["trial"], rate_hz=header["rate_hz"],
            subject_names=tuple(header["subject_names"]), seed=header["seed"], meta=header["meta"],
        )

