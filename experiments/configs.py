"""Experiment configs of ``danceestim paper`` and ``danceestim sweep``: frozen dataclasses with
dotted overrides (``--set hmm.n_mix=3``).

Each field says its meaning and its rules (:func:`experiments.settings.setting`: the help that
``--list-keys`` prints, bounds, choices). ``validate()`` checks every field by those rules
(:func:`~experiments.settings.check_fields`), the sections by their own checks, then the
combinations that would otherwise fail only after minutes of simulation: L <= N, V >= M,
windows that fit the dances and hold T samples, ... :func:`apply_overrides` validates the
result, and ``run_paper`` / ``run_sweep`` validate again before any simulation or compile.
Every error is a one-line ``ValueError`` naming the key (``hmm.n_segments``,
``sim.train_trials``, ...).

Imports: the library (``danceestim``: its configs, the window geometry) and
``experiments.settings``; the simulator only inside the checks that need it.
"""

from __future__ import annotations

import dataclasses

from danceestim.baselines import NNConfig
from danceestim.estimator import EstimatorConfig
from danceestim.experiments.settings import (
    SEED_MAX,
    apply_overrides,
    check_fields,
    check_seed,
    setting,
    to_dict,
    values,
)
from danceestim.features import window_samples
from danceestim.knowledge import measure_duration

__all__ = ["SimConfig", "RulesConfig", "PaperConfig", "SweepConfig", "default_config", "default_sweep_config",
           "apply_overrides", "to_dict", "MIN_TRAIN_TRIALS", "SEED_MAX", "check_seed", "max_window_s", "sample_rate_hz",
           "GRID_KEYS"]

MIN_TRAIN_TRIALS = 2
"""Fewest training trials (V, windows per transition and subject): with one, the NN baseline's
validation parts (its folds, or the ``nn.val_fraction`` hold-out) take the only sample of some
transitions out of a network's training samples, so it never learns them; two is the smallest
V at which every transition can be in both. The HMMs need V >= M on top (one window per
component)."""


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


def _subject_name(name: str, x) -> str:
    if not isinstance(x, str):
        raise ValueError(f"{name} must be subject names, got {type(x).__name__} {x!r}")
    return x


def _subjects(name: str, v) -> tuple[str, ...]:
    """Distinct names of the simulator's subjects (``sim.SUBJECTS``)."""
    from danceestim import sim

    subs = values(name, v, _subject_name)
    for x in subs:
        if x not in sim.SUBJECTS:
            raise ValueError(f"{name}: unknown subject {x!r}; known: {', '.join(sim.SUBJECTS)}")
    return subs


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """What is simulated: the leaders, the trials of each paper sequence, the recording."""

    subjects: tuple[str, ...] = setting(("A", "B", "C"), "the simulated leaders (A, B experienced, C novice; "
                                        "sim.SUBJECTS)", check=_subjects)
    train_trials: int = setting(15, "V: each paper sequence once per trial -> every transition V times", lo=1)
    test_trials: int = setting(15, "test trials of each paper sequence (the paper's 15)", lo=1)
    decimate: int = setting(10, "physics steps per recorded F/T sample (10: the 100 Hz recording)", lo=1)
    chunk_size: int = setting(256, "worlds per compiled MJX call (memory; batching changes float32 rounding)", lo=1)

    def validate(self, prefix: str = "sim") -> SimConfig:
        return check_fields(self, prefix)

    @property
    def rate_hz(self) -> float:
        return sample_rate_hz(self.decimate)


@dataclasses.dataclass(frozen=True)
class RulesConfig:
    """The threshold-rule baseline."""

    t_instant: float = setting(0.02, "seconds of F/T averaged at the boundary: the rules' input", lo=0.0,
                               lo_open=True)
    coverage: float = setting(0.9, "central quantile range of a candidate's training values a rule's interval spans",
                              lo=0.0, lo_open=True, hi=1.0)

    def validate(self, prefix: str = "rules") -> RulesConfig:
        return check_fields(self, prefix)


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
    """``danceestim paper``: the paper's experiment (every method on the same dances)."""

    seed: int = setting(0, "the run's seed: the training and test dances' keys (and so every result) derive from it",
                        seed=True)
    sim: SimConfig = setting(SimConfig(), "the simulated dances")
    hmm: EstimatorConfig = setting(EstimatorConfig(), "the paper's HMM step estimator (method \"hmm\", Baum-Welch)")
    nn: NNConfig = setting(NNConfig(), "the neural-network baseline (method \"nn\")")
    rules: RulesConfig = setting(RulesConfig(), "the threshold-rule baseline (method \"rules\")")
    hmm_mmi_steps: int = setting(100, "the one setting of the method \"hmm_mmi\" (beyond the paper): the \"hmm\" "
                                 "models fine-tuned discriminatively for this many steps (hmm.discriminative_lr and "
                                 "hmm.discriminative_gen_weight apply); 0 leaves the method out. hmm itself is the "
                                 "paper's Baum-Welch estimator, so hmm.discriminative_steps stays 0", lo=0)
    closed_loop: bool = setting(False, "also dance the test closed loop (danceestim paper --closed-loop): the "
                                "simulated robot executes each method's online decisions (hmm, hmm_mmi, nn) on the "
                                "same test dances (the same key), in each of closed_loop_modes")
    closed_loop_modes: tuple[str, ...] = setting(("halt", "recover"), "halt (the paper's protocol: a dance ends at its "
                                                 "first STOP or mistake) and/or recover (the robot detects a wrong "
                                                 "step, stops and rejoins at the next boundary)",
                                                 choices=("halt", "recover"))

    @property
    def mmi(self) -> EstimatorConfig | None:
        """The estimator config of "hmm_mmi" (``hmm`` fine-tuned ``hmm_mmi_steps``), or None."""
        return dataclasses.replace(self.hmm, discriminative_steps=self.hmm_mmi_steps) if self.hmm_mmi_steps else None

    def validate(self) -> PaperConfig:
        """Every field, then the combinations (L <= N, V >= M, windows that fit the dances)."""
        check_fields(self)
        if self.hmm.discriminative_steps != 0:
            raise ValueError(f"hmm.discriminative_steps = {self.hmm.discriminative_steps}: the paper's method \"hmm\" "
                             f"is Baum-Welch only; the fine-tuned variant \"hmm_mmi\" takes hmm_mmi_steps")
        rate = self.sim.rate_hz
        _check_window("hmm.t_effective", self.hmm.t_effective, self.hmm.offset, "hmm.n_segments", self.hmm.n_segments,
                      rate)
        _check_instant("nn.t_instant", self.nn.t_instant, rate)
        _check_instant("rules.t_instant", self.rules.t_instant, rate)
        _check_training(self.sim, self.hmm.n_mix, "hmm.n_mix")
        return self


GRID_KEYS = ("kappa", "n_last", "n_mix", "n_segments", "n_states", "t_effective")
"""The sweep's grid: changing only these in an existing folder keeps the cells both grids share."""


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """``danceestim sweep``: the hyperparameter grid (and the NN trade-off, a population)."""

    seed: int = setting(1, "the sweep's seed, not the paper's test seed: hyperparameters are chosen on other dances",
                        seed=True)
    sim: SimConfig = setting(SimConfig(), "the simulated dances")
    hmm: EstimatorConfig = setting(EstimatorConfig(), "the estimator settings the grid keys do not vary")
    nn: NNConfig = setting(NNConfig(), "the NN of the STOP/mistake trade-off (its seed plus the subject's index)")
    kappa: tuple[float, ...] = setting((1.0, 1.2, 1.5, 2.0, 3.0, 5.0, 10.0, 30.0, 100.0, 1000.0),
                                       "grid: the Evaluator's thresholds kappa (each >= 1)", lo=1.0)
    n_last: tuple[int, ...] = setting((1, 2, 3, 4), "grid: L, the last states counted (each at most the largest N)",
                                      lo=1)
    n_mix: tuple[int, ...] = setting((1, 2, 3), "grid: M, mixture components", lo=1)
    n_segments: tuple[int, ...] = setting((6, 8, 10), "grid: T, segments per window (and N = T states)", lo=1)
    n_states: tuple[int, ...] = setting((), "non-empty: T fixed at hmm.n_segments, these N, the general "
                                        "initialisation (init_left_to_right) instead of the paper's", lo=1, empty=True)
    t_effective: tuple[float, ...] = setting((0.3, 0.6), "grid: window lengths T_effective (s)", lo=0.0, lo_open=True,
                                             digits=6)
    population: int = setting(0, "> 0: also a population of this many subjects from sim.sample_subjects, success "
                              "vs skill", lo=0)
    population_trials: int = setting(10, "training and test trials of each sequence per population subject", lo=1)
    closed_loop: bool = setting(False, "also kappa x L in closed loop: the simulated robot acts on the estimator's "
                                "decisions (the paper's halt protocol)")

    def groups(self) -> list[tuple[int, int]]:
        """The trained groups as ``(T, N)`` pairs."""
        if self.n_states:
            return [(self.hmm.n_segments, int(n)) for n in self.n_states]
        return [(int(t), int(t)) for t in self.n_segments]

    def validate(self) -> SweepConfig:
        """Every field and grid value, then the combinations, before anything runs."""
        check_fields(self)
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
            _check_window("hmm.t_effective", self.hmm.t_effective, self.hmm.offset, "hmm.n_segments",
                          self.hmm.n_segments, rate)
            if self.population_trials < self.hmm.n_mix:
                raise ValueError(f"population_trials = {self.population_trials} is fewer than hmm.n_mix = "
                                 f"{self.hmm.n_mix}: the population's HMMs need V >= M")
        return self


def default_config() -> PaperConfig:
    return PaperConfig()


def default_sweep_config() -> SweepConfig:
    return SweepConfig()
