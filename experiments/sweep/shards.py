"""Shards of a sweep (cluster job arrays): the shard spec and the share of the work of each.

``run_sweep(..., shard=Shard(i, n))`` runs only shard i of n. The work units are, in this
order, the groups (T, N) sorted, the NN trade-off of each subject (``sim.subjects`` order)
and the population (if any); unit k (from 0) belongs to shard ``k mod n + 1``
(:func:`work_units`, :func:`share_of`), so the shards are disjoint, balanced and together
cover the grid. :mod:`experiments.sweep.merge` joins the finished shards.

Imports the standard library and :mod:`experiments.configs` only.
"""

from __future__ import annotations

import re
from typing import NamedTuple

from danceestim.experiments.configs import SweepConfig


class Shard(NamedTuple):
    """Shard ``index`` of ``count`` (1 <= index <= count): ``--shard 2/4``."""

    index: int
    count: int

    @classmethod
    def parse(cls, text) -> Shard:
        """``"2/4"`` -> ``Shard(2, 4)``; anything else is a one-line ValueError."""
        m = re.fullmatch(r"\s*([0-9]+)\s*/\s*([0-9]+)\s*", str(text))
        if not m:
            raise ValueError(f"bad --shard {str(text)!r}: expected I/N, shard I of N with whole numbers 1 <= I <= N "
                             "(e.g. 2/4)")
        i, n = int(m[1]), int(m[2])
        if n < 1:
            raise ValueError(f"bad --shard {str(text)!r}: the number of shards N must be at least 1")
        if not 1 <= i <= n:
            raise ValueError(f"bad --shard {str(text)!r}: shard I must be 1 to {n} (I/N with 1 <= I <= N)")
        return cls(i, n)

    @property
    def spec(self) -> str:
        return f"{self.index}/{self.count}"

    @property
    def folder_name(self) -> str:
        """The default folder of the shard (under the sweep's ``--out``): ``shard-2-of-4``."""
        return f"shard-{self.index}-of-{self.count}"


SHARD_FOLDERS = "shard-*-of-*"
"""Where ``--merge`` without folders looks for the shards (under ``--out``)."""


def work_units(cfg: SweepConfig) -> list[tuple[str, object]]:
    """The sweep's work in shard order: ``("group", (T, N))`` for the sorted groups, then
    ``("nn", subject)`` for each subject's NN trade-off, then ``("population", None)``."""
    units: list[tuple[str, object]] = [("group", tuple(g)) for g in sorted(cfg.groups())]
    units += [("nn", s) for s in cfg.sim.subjects]
    if cfg.population > 0:
        units.append(("population", None))
    return units


class Share(NamedTuple):
    """What one shard (or the whole run) computes."""

    groups: list  # (T, N), in cfg.groups() order
    nn_subjects: list  # in sim.subjects order
    population: bool


def share_of(cfg: SweepConfig, shard: Shard | None) -> Share:
    """The work of ``shard`` (None: everything): unit k of :func:`work_units` goes to shard
    ``k mod n + 1`` (a ValueError if there are fewer units than shards)."""
    units = work_units(cfg)
    if shard is not None and cfg.closed_loop:
        raise ValueError("closed_loop=true runs in one process (its kappa x L closed-loop dances are one unit "
                         "that no shard merge joins yet): drop --shard, or run the closed loop separately")
    if shard is not None:
        if shard.count > len(units):
            what = f"{len(cfg.groups())} groups (T, N), {len(cfg.sim.subjects)} NN trade-offs" + (
                ", the population" if cfg.population > 0 else "")
            raise ValueError(f"--shard {shard.spec}: this sweep has only {len(units)} units of work to share ({what}), "
                             f"fewer than {shard.count} shards: use at most {len(units)}")
        units = units[shard.index - 1::shard.count]
    return Share([g for g in cfg.groups() if ("group", tuple(g)) in units],
                 [s for s in cfg.sim.subjects if ("nn", s) in units], ("population", None) in units)


def share_json(share: Share) -> dict:
    return {"groups": [list(g) for g in share.groups], "nn_subjects": list(share.nn_subjects),
            "population": share.population}
