"""Experiment configs: frozen dataclasses with dotted overrides (``--set hmm.n_mix=3``)."""

from __future__ import annotations

import dataclasses
import json
import typing
from typing import Any, Sequence

from danceestim.baselines import NNConfig
from danceestim.estimator import EstimatorConfig

__all__ = ["SimConfig", "RulesConfig", "PaperConfig", "SweepConfig", "default_config", "default_sweep_config",
           "apply_overrides", "to_dict"]


@dataclasses.dataclass(frozen=True)
class SimConfig:
    subjects: tuple[str, ...] = ("A", "B", "C")
    train_trials: int = 15  # V: each paper sequence once per trial -> every transition V times
    test_trials: int = 15  # the paper's 15 trials of each sequence
    decimate: int = 10  # 100 Hz recording
    chunk_size: int = 256


@dataclasses.dataclass(frozen=True)
class RulesConfig:
    t_instant: float = 0.02
    coverage: float = 0.9


@dataclasses.dataclass(frozen=True)
class PaperConfig:
    seed: int = 0
    sim: SimConfig = SimConfig()
    hmm: EstimatorConfig = EstimatorConfig()
    nn: NNConfig = NNConfig()
    rules: RulesConfig = RulesConfig()
    discriminative: bool = True  # also run "hmm_mmi": the HMMs fine-tuned discriminatively
    discriminative_steps: int = 100


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    seed: int = 1  # not the paper's test seed: hyperparameters are chosen on other dances
    sim: SimConfig = SimConfig()
    hmm: EstimatorConfig = EstimatorConfig()
    kappa: tuple[float, ...] = (1.0, 1.2, 1.5, 2.0, 3.0, 5.0, 10.0, 30.0, 100.0, 1000.0)
    n_last: tuple[int, ...] = (1, 2, 3, 4)
    n_mix: tuple[int, ...] = (1, 2, 3)
    n_segments: tuple[int, ...] = (6, 8, 10)  # T (and N = T)
    n_states: tuple[int, ...] = ()  # non-empty: T fixed at hmm.n_segments, these N, general init
    t_effective: tuple[float, ...] = (0.3, 0.6)
    population: int = 0  # > 0: also a population from sim.sample_subjects, success vs skill
    population_trials: int = 10


def default_config() -> PaperConfig:
    return PaperConfig()


def default_sweep_config() -> SweepConfig:
    return SweepConfig()


def _coerce(value: str, typ):
    origin = typing.get_origin(typ)
    if typ is bool:
        if value.lower() in ("1", "true", "yes"):
            return True
        if value.lower() in ("0", "false", "no"):
            return False
        raise ValueError(f"not a boolean: {value!r}")
    if origin is tuple or typ is tuple:
        args = typing.get_args(typ)
        inner = args[0] if args else str
        items = [v for v in value.strip("()[]").split(",") if v.strip()]
        return tuple(_coerce(v.strip(), inner) for v in items)
    if origin is typing.Union or str(origin) == "types.UnionType":
        args = [a for a in typing.get_args(typ) if a is not type(None)]
        if value.lower() == "none":
            return None
        return _coerce(value, args[0])
    if typ in (int, float, str):
        return typ(value)
    raise ValueError(f"cannot set a field of type {typ}")


def apply_overrides(cfg, overrides: Sequence[str]):
    """Apply ``key.sub=value`` overrides to a nested frozen dataclass; unknown keys are errors."""
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"override {item!r} is not of the form key=value")
        path, value = item.split("=", 1)
        cfg = _set(cfg, path.strip().split("."), value.strip(), path)
    return cfg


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
    out = dataclasses.replace(obj, **{parts[0]: new})
    if hasattr(out, "validate"):
        out.validate()
    return out


def to_dict(cfg) -> dict[str, Any]:
    return json.loads(json.dumps(dataclasses.asdict(cfg)))
