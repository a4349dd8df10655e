"""Experiment configs: frozen dataclasses with dotted overrides (``--set hmm.n_mix=3``).

Every config checks itself (``validate()``: each field's type and range, and the combinations
that would otherwise fail only after minutes of simulation: L <= N, V >= M, windows that fit
the dances and hold T samples, ...). :func:`apply_overrides` validates the result, and
``run_paper`` / ``run_sweep`` validate again before any simulation or compile. Every error is
a one-line ``ValueError`` naming the key (``hmm.n_segments``, ``sim.train_trials``, ...).
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import types
import typing
from collections.abc import Callable, Sequence
from typing import Any

from danceestim.baselines import NNConfig
from danceestim.estimator import EstimatorConfig
from danceestim.features import window_samples
from danceestim.knowledge import measure_duration

__all__ = ["SimConfig", "RulesConfig", "PaperConfig", "SweepConfig", "default_config", "default_sweep_config",
           "apply_overrides", "to_dict", "MIN_TRAIN_TRIALS", "SEED_MAX", "check_seed", "max_window_s", "sample_rate_hz"]

MIN_TRAIN_TRIALS = 2
"""Fewest training trials (V, windows per transition and subject): with one, the NN baseline's
validation parts (its folds, or the ``nn.val_fraction`` hold-out) take the only sample of some
transitions out of a network's training samples, so it never learns them; two is the smallest
V at which every transition can be in both. The HMMs need V >= M on top (one window per
component)."""


SEED_MAX = 2**32 - 1
"""Largest seed of a run: ``jax.random.key(seed)`` keeps only the seed's low 32 bits (JAX
without 64-bit mode, as here), so seed ``2**32`` would repeat seed 0's dances bit for bit, and
it overflows from ``2**63`` on."""


def check_seed(name: str, v) -> int:
    """A run's seed: an integer in ``0 ..`` :data:`SEED_MAX` (a one-line ValueError naming ``name``)."""
    if isinstance(v, bool) or not isinstance(v, int):
        raise ValueError(f"{name} must be an integer, got {type(v).__name__} {v!r}")
    if v < 0:
        raise ValueError(f"{name} must be >= 0, got {v}")
    if v > SEED_MAX:
        raise ValueError(f"{name} must be <= {SEED_MAX} (2**32 - 1: the random key keeps a seed's low 32 bits, so "
                         f"larger seeds would repeat smaller ones), got {v}")
    return v


def sample_rate_hz(decimate: int) -> float:
    """Recording rate of the simulated F/T data: the physics rate over ``decimate``."""
    from danceestim.sim.model import mj_model

    return 1.0 / (float(mj_model().opt.timestep) * decimate)


def max_window_s() -> float:
    """Longest window (``t_effective + |offset|``) that fits every step of every dance: half a
    waltz measure at the fastest nominal tempo of the default subjects (90 bpm: 1.0 s). A
    trial's tempo varies around the nominal one by a few bpm (``tempo_std`` <= 4), so half a
    measure leaves ample room; the first window of a dance must end after the dance starts,
    and a window never reaches more than half a step into the step before."""
    from danceestim import sim

    return 0.5 * measure_duration(max(s.tempo_bpm for s in sim.SUBJECTS.values()))


def _checked(prefix: str, section) -> None:
    """Run a library config's ``validate()``; its errors (TypeError or ValueError) become
    one-line ValueErrors naming the key under ``prefix`` (``n_mix ...`` -> ``hmm.n_mix ...``)."""
    try:
        section.validate()
    except (TypeError, ValueError) as exc:
        msg = " ".join(str(exc).split()) or type(exc).__name__
        first = re.match(r"[A-Za-z_][A-Za-z_0-9]*", msg)
        names = {f.name for f in dataclasses.fields(section)}
        raise ValueError(f"{prefix}.{msg}" if first and first.group() in names else f"{prefix}: {msg}") from None


def _int(name: str, v, *, lo: int | None = None, hi: int | None = None) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise ValueError(f"{name} must be an integer, got {type(v).__name__} {v!r}")
    if lo is not None and v < lo:
        raise ValueError(f"{name} must be >= {lo}, got {v}")
    if hi is not None and v > hi:
        raise ValueError(f"{name} must be <= {hi}, got {v}")
    return v


def _real(name: str, v, *, lo: float | None = None, lo_open: bool = False, hi: float | None = None) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError(f"{name} must be a number, got {type(v).__name__} {v!r}")
    if not math.isfinite(v):
        raise ValueError(f"{name} must be a finite number, got {v}")
    if lo is not None and (v < lo or (lo_open and v == lo)):
        raise ValueError(f"{name} must be {'>' if lo_open else '>='} {lo:g}, got {v:g}")
    if hi is not None and v > hi:
        raise ValueError(f"{name} must be <= {hi:g}, got {v:g}")
    return float(v)


def _closed_loop_mode(name: str, v) -> str:
    if v not in ("halt", "recover"):
        raise ValueError(f"{name} entries must be 'halt' or 'recover', got {v!r}")
    return v


def _values(name: str, v, check: Callable[[str, Any], Any], *, allow_empty: bool = False, key=lambda x: x) -> tuple:
    """A tuple of distinct values, each checked (``key`` normalises before the duplicate check)."""
    if isinstance(v, (str, bytes)) or not isinstance(v, (tuple, list)):
        raise ValueError(f"{name} must be a tuple of values, got {type(v).__name__} {v!r}")
    if not v and not allow_empty:
        raise ValueError(f"{name} must not be empty")
    out = tuple(check(name, x) for x in v)
    seen = set()
    for x in out:
        if key(x) in seen:
            raise ValueError(f"{name} has {x!r} twice")
        seen.add(key(x))
    return out


def _check_window(te_key: str, t_effective: float, offset: float, t_key: str, n_segments: int, rate: float) -> None:
    """A window of ``t_effective`` s ending ``offset`` s after a boundary fits every step and
    spans at least one sample period per segment (the Feature Extractor's requirement,
    ``features.segment_edges``: ``t_effective * rate >= n_segments``, fractional samples allowed)."""
    limit = max_window_s()
    if t_effective + abs(offset) > limit + 1e-9:
        with_offset = f" + |hmm.offset| = {t_effective + abs(offset):g} s" if offset else ""
        raise ValueError(f"{te_key} = {t_effective:g} s{with_offset} is longer than {limit:g} s, half a waltz measure "
                         f"at the subjects' tempo: the windows would not fit the steps")
    samples = window_samples(t_effective, rate)
    if samples < n_segments:
        raise ValueError(f"{te_key} = {t_effective:g} s is {samples:.15g} samples at {rate:g} Hz, fewer than "
                         f"{t_key} = {n_segments}: every segment needs a sample period (longer windows or a lower "
                         f"sim.decimate)")


def _check_instant(name: str, t_instant: float, rate: float) -> None:
    if window_samples(t_instant, rate) < 1:
        raise ValueError(f"{name} = {t_instant:g} s is shorter than one sample at {rate:g} Hz")


@dataclasses.dataclass(frozen=True)
class SimConfig:
    subjects: tuple[str, ...] = ("A", "B", "C")
    train_trials: int = 15  # V: each paper sequence once per trial -> every transition V times
    test_trials: int = 15  # the paper's 15 trials of each sequence
    decimate: int = 10  # 100 Hz recording
    chunk_size: int = 256  # worlds per compiled MJX call (memory; batching changes float32 rounding)

    def validate(self) -> "SimConfig":
        from danceestim import sim

        subs = _values("sim.subjects", self.subjects, lambda n, x: x if isinstance(x, str) else
                       _raise(f"{n} must be subject names, got {type(x).__name__} {x!r}"))
        for x in subs:
            if x not in sim.SUBJECTS:
                raise ValueError(f"sim.subjects: unknown subject {x!r}; known: {', '.join(sim.SUBJECTS)}")
        _int("sim.train_trials", self.train_trials, lo=1)
        _int("sim.test_trials", self.test_trials, lo=1)
        _int("sim.decimate", self.decimate, lo=1)
        _int("sim.chunk_size", self.chunk_size, lo=1)
        return self

    @property
    def rate_hz(self) -> float:
        return sample_rate_hz(self.decimate)


def _raise(msg):
    raise ValueError(msg)


@dataclasses.dataclass(frozen=True)
class RulesConfig:
    t_instant: float = 0.02
    coverage: float = 0.9

    def validate(self) -> "RulesConfig":
        _real("rules.t_instant", self.t_instant, lo=0.0, lo_open=True)
        _real("rules.coverage", self.coverage, lo=0.0, lo_open=True, hi=1.0)
        return self


def _check_training(sim_cfg: SimConfig, n_mix: int, what: str) -> None:
    v = sim_cfg.train_trials
    if v < n_mix:
        raise ValueError(f"sim.train_trials = {v} is fewer than {what} = {n_mix}: an HMM with M mixture components "
                         f"needs V >= M training windows per transition")
    if v < MIN_TRAIN_TRIALS:
        raise ValueError(f"sim.train_trials = {v}: the NN baseline needs at least {MIN_TRAIN_TRIALS} "
                         f"(its validation folds would take the only sample of some transitions)")


@dataclasses.dataclass(frozen=True)
class PaperConfig:
    seed: int = 0
    sim: SimConfig = SimConfig()
    hmm: EstimatorConfig = EstimatorConfig()
    nn: NNConfig = NNConfig()
    rules: RulesConfig = RulesConfig()
    hmm_mmi_steps: int = 100
    """The one setting of the method "hmm_mmi" (beyond the paper): the "hmm" models fine-tuned
    discriminatively for this many steps (``hmm.discriminative_lr`` and
    ``hmm.discriminative_gen_weight`` apply); 0 leaves the method out. ``hmm`` itself is the
    paper's Baum-Welch estimator, so ``hmm.discriminative_steps`` stays 0."""
    closed_loop: bool = False
    """Also dance the test closed loop (``danceestim paper --closed-loop``): the simulated robot
    executes each method's online decisions (``hmm``, ``hmm_mmi``, ``nn``) on the same test
    dances (the same key), in each of ``closed_loop_modes``."""
    closed_loop_modes: tuple[str, ...] = ("halt", "recover")
    """``halt`` (the paper's protocol: a dance ends at its first STOP or mistake) and/or
    ``recover`` (the robot detects a wrong step, stops and rejoins at the next boundary)."""

    @property
    def mmi(self) -> EstimatorConfig | None:
        """The estimator config of "hmm_mmi" (``hmm`` fine-tuned ``hmm_mmi_steps``), or None."""
        return dataclasses.replace(self.hmm, discriminative_steps=self.hmm_mmi_steps) if self.hmm_mmi_steps else None

    def validate(self) -> "PaperConfig":
        """Every field, then the combinations (L <= N, V >= M, windows that fit the dances)."""
        check_seed("seed", self.seed)
        self.sim.validate()
        _checked("hmm", self.hmm)
        _checked("nn", self.nn)
        self.rules.validate()
        _int("hmm_mmi_steps", self.hmm_mmi_steps, lo=0)
        if not isinstance(self.closed_loop, bool):
            raise TypeError(f"closed_loop must be true or false, got {self.closed_loop!r}")
        _values("closed_loop_modes", self.closed_loop_modes, _closed_loop_mode)
        if self.hmm.discriminative_steps != 0:
            raise ValueError(f"hmm.discriminative_steps = {self.hmm.discriminative_steps}: the paper's method \"hmm\" "
                             f"is Baum-Welch only; the fine-tuned variant \"hmm_mmi\" takes hmm_mmi_steps")
        rate = self.sim.rate_hz
        _check_window("hmm.t_effective", self.hmm.t_effective, self.hmm.offset, "hmm.n_segments", self.hmm.n_segments, rate)
        _check_instant("nn.t_instant", self.nn.t_instant, rate)
        _check_instant("rules.t_instant", self.rules.t_instant, rate)
        _check_training(self.sim, self.hmm.n_mix, "hmm.n_mix")
        return self


GRID_KEYS = ("kappa", "n_last", "n_mix", "n_segments", "n_states", "t_effective")
"""The sweep's grid: changing only these in an existing folder keeps the cells both grids share."""


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    seed: int = 1  # not the paper's test seed: hyperparameters are chosen on other dances
    sim: SimConfig = SimConfig()
    hmm: EstimatorConfig = EstimatorConfig()
    nn: NNConfig = NNConfig()  # the NN of the STOP/mistake trade-off (its seed + subject index)
    kappa: tuple[float, ...] = (1.0, 1.2, 1.5, 2.0, 3.0, 5.0, 10.0, 30.0, 100.0, 1000.0)
    n_last: tuple[int, ...] = (1, 2, 3, 4)
    n_mix: tuple[int, ...] = (1, 2, 3)
    n_segments: tuple[int, ...] = (6, 8, 10)  # T (and N = T)
    n_states: tuple[int, ...] = ()  # non-empty: T fixed at hmm.n_segments, these N, general init
    t_effective: tuple[float, ...] = (0.3, 0.6)
    population: int = 0  # > 0: also a population from sim.sample_subjects, success vs skill
    population_trials: int = 10
    closed_loop: bool = False  # also kappa x L in closed loop (the robot acts on its decisions)

    def groups(self) -> list[tuple[int, int]]:
        """The trained groups as ``(T, N)`` pairs."""
        if self.n_states:
            return [(self.hmm.n_segments, int(n)) for n in self.n_states]
        return [(int(t), int(t)) for t in self.n_segments]

    def validate(self) -> "SweepConfig":
        """Every field and grid value, then the combinations, before anything runs."""
        check_seed("seed", self.seed)
        self.sim.validate()
        _checked("hmm", self.hmm)
        _checked("nn", self.nn)
        _values("kappa", self.kappa, lambda n, x: _real(n, x, lo=1.0))
        _values("n_last", self.n_last, lambda n, x: _int(n, x, lo=1))
        _values("n_mix", self.n_mix, lambda n, x: _int(n, x, lo=1))
        _values("n_segments", self.n_segments, lambda n, x: _int(n, x, lo=1))
        _values("n_states", self.n_states, lambda n, x: _int(n, x, lo=1), allow_empty=True)
        _values("t_effective", self.t_effective, lambda n, x: _real(n, x, lo=0.0, lo_open=True), key=lambda x: round(x, 6))
        _int("population", self.population, lo=0)
        _int("population_trials", self.population_trials, lo=1)
        if not isinstance(self.closed_loop, bool):
            raise TypeError(f"closed_loop must be true or false, got {self.closed_loop!r}")
        groups = self.groups()
        n_max = max(n for _, n in groups)
        too_big = [l_ for l_ in self.n_last if l_ > n_max]
        if too_big:
            raise ValueError(f"n_last = {too_big[0]} is larger than every N in the grid (the largest is {n_max}): "
                             f"L counts the last of the N states")
        _check_training(self.sim, max(self.n_mix), "the largest n_mix")
        rate = self.sim.rate_hz
        t_key = "hmm.n_segments" if self.n_states else "n_segments"
        for t in sorted({t for t, _ in groups}):
            for te in self.t_effective:
                _check_window("t_effective", te, self.hmm.offset, t_key, t, rate)
        _check_instant("nn.t_instant", self.nn.t_instant, rate)
        if self.population > 0:
            _check_window("hmm.t_effective", self.hmm.t_effective, self.hmm.offset, "hmm.n_segments", self.hmm.n_segments, rate)
            if self.population_trials < self.hmm.n_mix:
                raise ValueError(f"population_trials = {self.population_trials} is fewer than hmm.n_mix = "
                                 f"{self.hmm.n_mix}: the population's HMMs need V >= M")
        return self


def default_config() -> PaperConfig:
    return PaperConfig()


def default_sweep_config() -> SweepConfig:
    return SweepConfig()


_INT = re.compile(r"[+-]?[0-9]+")


def _coerce(value: str, typ):
    """The value of one field from its ``--set`` text; a ValueError says what was expected."""
    origin = typing.get_origin(typ)
    if typ is bool:
        if value.lower() in ("1", "true", "yes"):
            return True
        if value.lower() in ("0", "false", "no"):
            return False
        raise ValueError(f"expected true or false, got {value!r}")
    if origin is tuple or typ is tuple:
        args = typing.get_args(typ)
        inner = args[0] if args else str
        items = [v for v in value.strip().removeprefix("(").removesuffix(")").removeprefix("[").removesuffix("]").split(",")]
        if len(items) == 1 and not items[0].strip():
            return ()
        if any(not v.strip() for v in items):
            raise ValueError(f"expected comma-separated values, got an empty item in {value!r}")
        return tuple(_coerce(v.strip(), inner) for v in items)
    if origin is typing.Union or origin is types.UnionType:
        args = [a for a in typing.get_args(typ) if a is not type(None)]
        if value.lower() == "none":
            return None
        return _coerce(value, args[0])
    if typ is int:
        if not _INT.fullmatch(value):
            raise ValueError(f"expected an integer, got {value!r}")
        return int(value)
    if typ is float:
        try:
            x = float(value)
        except ValueError:
            raise ValueError(f"expected a number, got {value!r}") from None
        if not math.isfinite(x):
            raise ValueError(f"expected a finite number, got {value!r}")
        return x
    if typ is str:
        return value
    raise ValueError(f"cannot set a field of type {typ}")


def apply_overrides(cfg, overrides: Sequence[str]):
    """Apply ``key.sub=value`` overrides to a nested frozen dataclass, then ``validate()`` the
    result (all overrides first: a combination may need several of them)."""
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"override {item!r} is not of the form key=value")
        path, value = item.split("=", 1)
        cfg = _set(cfg, path.strip().split("."), value.strip(), path.strip())
    return cfg.validate() if hasattr(cfg, "validate") else cfg


def _set(obj, parts, value, full):
    hints = typing.get_type_hints(type(obj))
    names = {f.name for f in dataclasses.fields(obj)}
    if parts[0] not in names:
        raise ValueError(f"unknown config key {full!r}: {type(obj).__name__} has {', '.join(sorted(names))}")
    cur = getattr(obj, parts[0])
    if len(parts) == 1:
        if dataclasses.is_dataclass(cur):
            raise ValueError(f"{full!r} is a section, not a value")
        try:
            new = _coerce(value, hints[parts[0]])
        except ValueError as exc:
            raise ValueError(f"bad value for {full!r}: {exc}") from None
    else:
        if not dataclasses.is_dataclass(cur):
            raise ValueError(f"unknown config key {full!r}")
        new = _set(cur, parts[1:], value, full)
    return dataclasses.replace(obj, **{parts[0]: new})


def to_dict(cfg) -> dict[str, Any]:
    return json.loads(json.dumps(dataclasses.asdict(cfg)))
