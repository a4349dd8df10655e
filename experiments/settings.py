"""What every command's config is made of: fields that carry their help and rules, the one
validation helper, ``--set`` overrides, ``--show-config`` and the ``--list-keys`` listing.

A config is a frozen dataclass whose fields are made with :func:`setting`: a default, the
field's meaning (``metadata["help"]``, what ``--list-keys`` prints) and its rules, which
:func:`check_fields` applies according to the field's type:

* ``lo``, ``hi``, ``lo_open``: bounds of a number (or of every number of a tuple);
* ``choices``: the values a string (or every string of a tuple) may take;
* ``seed``: a run's seed (:func:`check_seed`);
* ``empty``: a tuple may be empty; ``repeats``: it may hold a value twice (both refused
  otherwise); ``digits``: floats of a tuple are duplicates when equal to that many decimals;
* ``check``: a function ``(key, value) -> value`` that replaces the checks by type.

A section (a field holding another config) is checked by its own ``validate(prefix)``, in
field order with the rest. The library's configs (``danceestim.estimator.EstimatorConfig``,
``danceestim.baselines.NNConfig``) are sections without metadata: :func:`check_library` runs
their ``validate()`` and names the key; their help is the comment on the field's line in their
source, else the docstring after it, else :data:`LIBRARY_HELP`.

Every error is a one-line ``ValueError`` naming the key (``sim.train_trials``, ``hmm.n_mix``).

Imports: the standard library only; ``danceestim.validation`` (which loads JAX) inside the checks.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import io
import json
import math
import os
import re
import sys
import types
import typing
from collections.abc import Callable, Sequence
from typing import Any

__all__ = ["setting", "is_setting", "check_fields", "check_library", "check_seed", "SEED_MAX", "values",
           "apply_overrides", "to_dict", "text", "help_of", "config_keys", "format_keys", "print_keys", "print_config",
           "LIBRARY_HELP"]

RULES = ("lo", "hi", "lo_open", "choices", "seed", "empty", "repeats", "digits", "check")
"""The rules a :func:`setting` may carry (see the module docstring)."""

SEED_MAX = 2**32 - 1
"""Largest seed of a run: ``jax.random.key(seed)`` keeps only the seed's low 32 bits (JAX
without 64-bit mode, as here), so seed ``2**32`` would repeat seed 0's dances bit for bit, and
it overflows from ``2**63`` on."""


def setting(default, help: str, **rules):
    """A config field: its ``default``, its meaning ``help`` and its ``rules`` (field metadata)."""
    unknown = sorted(set(rules) - set(RULES))
    if unknown:
        raise TypeError(f"unknown rule(s) {', '.join(unknown)}; known: {', '.join(RULES)}")
    return dataclasses.field(default=default, metadata={"help": help, **rules})


# ---------------------------------------------------------------------------- validation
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


def values(name: str, v, check: Callable[[str, Any], Any], *, allow_empty: bool = False, distinct: bool = True,
           key: Callable[[Any], Any] = lambda x: x) -> tuple:
    """A tuple of values, each checked; distinct unless ``distinct`` is False (``key``
    normalises before the duplicate check)."""
    if isinstance(v, (str, bytes)) or not isinstance(v, (tuple, list)):
        raise ValueError(f"{name} must be a tuple of values, got {type(v).__name__} {v!r}")
    if not v and not allow_empty:
        raise ValueError(f"{name} must not be empty")
    out = tuple(check(name, x) for x in v)
    if distinct:
        seen = set()
        for x in out:
            if key(x) in seen:
                raise ValueError(f"{name} has {x!r} twice")
            seen.add(key(x))
    return out


def _alternatives(choices) -> str:
    quoted = [repr(c) for c in choices]
    return quoted[0] if len(quoted) == 1 else ", ".join(quoted[:-1]) + " or " + quoted[-1]


def _one(name: str, v, typ, rules: dict, *, entry: bool = False):
    """One value of type ``typ`` (not a tuple) under ``rules``."""
    from danceestim.validation import check_int, check_real

    if rules.get("seed"):
        return check_seed(name, v)
    if typ is bool:
        if not isinstance(v, bool):
            raise ValueError(f"{name} must be true or false, got {v!r}")
        return v
    if typ is int:
        try:
            return check_int(name, v, lo=rules.get("lo"), hi=rules.get("hi"))
        except TypeError as exc:
            raise ValueError(str(exc)) from None
    if typ is float:
        try:
            x = check_real(name, v)
        except TypeError as exc:
            raise ValueError(str(exc)) from None
        lo, hi, lo_open = rules.get("lo"), rules.get("hi"), rules.get("lo_open", False)
        if lo is not None and (x < lo or (lo_open and x == lo)):
            raise ValueError(f"{name} must be {'>' if lo_open else '>='} {lo:g}, got {x:g}")
        if hi is not None and x > hi:
            raise ValueError(f"{name} must be <= {hi:g}, got {x:g}")
        return x
    if typ is str:
        choices = rules.get("choices")
        if choices is not None and v not in choices:
            raise ValueError(f"{name}{' entries' if entry else ''} must be {_alternatives(choices)}, got {v!r}")
        if not isinstance(v, str):
            raise ValueError(f"{name}{' entries' if entry else ''} must be text, got {type(v).__name__} {v!r}")
        return v
    raise TypeError(f"{name}: no rules for fields of type {typ}")


def _value(name: str, v, typ, rules: dict):
    """A field's value of type ``typ`` under its ``rules`` (see the module docstring)."""
    if "check" in rules:
        return rules["check"](name, v)
    origin = typing.get_origin(typ)
    if origin is typing.Union or origin is types.UnionType:
        if v is None:
            return None
        [typ] = [a for a in typing.get_args(typ) if a is not type(None)]
        origin = typing.get_origin(typ)
    if origin is tuple or typ is tuple:
        inner = (typing.get_args(typ) or (str,))[0]
        digits = rules.get("digits")
        return values(name, v, lambda n, x: _one(n, x, inner, rules, entry=True), allow_empty=rules.get("empty", False),
                      distinct=not rules.get("repeats", False),
                      key=(lambda x: round(x, digits)) if digits is not None else (lambda x: x))
    return _one(name, v, typ, rules)


@functools.cache
def _hints(cls) -> dict:
    return typing.get_type_hints(cls)


def is_setting(f: dataclasses.Field) -> bool:
    """Whether a dataclass field was made with :func:`setting` (else: a library config's field)."""
    return "help" in f.metadata


def check_fields(cfg, prefix: str = ""):
    """Check every field of the config ``cfg`` in field order, each named ``prefix.field``: a
    value against its type and the rules of its :func:`setting`; a section by its own
    ``validate(prefix)`` (a library config: :func:`check_library`). Returns ``cfg``."""
    hints = _hints(type(cfg))
    for f in dataclasses.fields(cfg):
        name, v, typ = f"{prefix}.{f.name}" if prefix else f.name, getattr(cfg, f.name), hints[f.name]
        if isinstance(typ, type) and dataclasses.is_dataclass(typ):
            if not isinstance(v, typ):
                raise ValueError(f"{name} must be a {typ.__name__}, got {type(v).__name__} {v!r}")
            if any(is_setting(g) for g in dataclasses.fields(v)):
                v.validate(name)
            else:
                check_library(name, v)
            continue
        _value(name, v, typ, dict(f.metadata))
    return cfg


def check_library(prefix: str, section) -> None:
    """Run a library config's ``validate()``; its errors (TypeError or ValueError), which start
    with the field's name, become one-line ValueErrors naming the key (``n_mix ...`` ->
    ``hmm.n_mix ...``)."""
    try:
        section.validate()
    except (TypeError, ValueError) as exc:
        msg = " ".join(str(exc).split()) or type(exc).__name__
        named = any(msg.startswith(f.name) and not _word_char(msg[len(f.name):len(f.name) + 1])
                    for f in dataclasses.fields(section))
        raise ValueError(f"{prefix}.{msg}" if named else f"{prefix}: {msg}") from None


def _word_char(c: str) -> bool:
    return c.isalnum() or c == "_"


# ---------------------------------------------------------------------------- --set overrides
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
        items = value.strip().removeprefix("(").removesuffix(")").removeprefix("[").removesuffix("]").split(",")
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


def apply_overrides(cfg, overrides: Sequence[str], *, validate: bool = True):
    """Apply ``key.sub=value`` overrides to a nested frozen dataclass, then ``validate()`` the
    result (all overrides first: a combination may need several of them) unless ``validate``
    is False."""
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"override {item!r} is not of the form key=value")
        path, value = item.split("=", 1)
        cfg = _set(cfg, path.strip().split("."), value.strip(), path.strip())
    return cfg.validate() if validate and hasattr(cfg, "validate") else cfg


def _set(obj, parts, value, full):
    hints = _hints(type(obj))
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
    """The config as plain JSON data (sections as nested objects, tuples as lists)."""
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def text(value) -> str:
    """A value as ``--set`` takes it."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if value is None:
        return "none"
    if isinstance(value, (tuple, list)):
        return ",".join(text(v) for v in value) or "()"
    return str(value)


# ---------------------------------------------------------------------------- help and --list-keys
LIBRARY_HELP = {
    ("EstimatorConfig", "kappa"): "the Evaluator's threshold: STOP unless the best step is kappa times as likely as "
                                  "the second",
    ("EstimatorConfig", "cov_floor"): "floor on the Gaussians' covariance eigenvalues (scaled units)",
    ("EstimatorConfig", "n_iter"): "Baum-Welch iterations",
    ("EstimatorConfig", "discriminative_lr"): "learning rate of the MMI fine-tuning",
    ("EstimatorConfig", "discriminative_gen_weight"): "weight of the generative term in the MMI fine-tuning loss",
    ("NNConfig", "widths"): "hidden-layer widths tried (the best out-of-fold loss is kept)",
    ("NNConfig", "learning_rates"): "learning rates tried (the best out-of-fold loss is kept)",
    ("NNConfig", "folds"): "networks in the K-fold committee (1: one network on a val_fraction hold-out)",
    ("NNConfig", "val_fraction"): "share of the training samples held out for validation (folds = 1 only)",
    ("NNConfig", "kappa_grid"): "the STOP thresholds tried when kappa is none",
    ("NNConfig", "t_instant"): "seconds of F/T averaged at the boundary: the NN's input",
    ("NNConfig", "seed"): "initialisation seed (plus the subject's index)",
}
"""Meanings of library config fields whose source has no comment or docstring for them."""


@functools.cache
def _source_notes(cls) -> dict[str, str]:
    """The meanings a dataclass's source gives its fields: the comment on the field's line, else
    the docstring right after it (none for a class without source)."""
    import ast
    import inspect
    import textwrap
    import tokenize

    notes: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            src = textwrap.dedent(inspect.getsource(klass))
        except (OSError, TypeError):
            continue
        comments = {}
        with contextlib.suppress(tokenize.TokenError, IndentationError):
            for tok in tokenize.generate_tokens(io.StringIO(src).readline):
                if tok.type == tokenize.COMMENT:
                    comments[tok.start[0]] = tok.string.lstrip("#").strip()
        body = ast.parse(src).body[0].body
        for i, node in enumerate(body):
            if not (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)):
                continue
            note = comments.get(node.lineno, "")
            nxt = body[i + 1] if i + 1 < len(body) else None
            if not note and isinstance(nxt, ast.Expr) and isinstance(getattr(nxt, "value", None), ast.Constant) \
                    and isinstance(nxt.value.value, str):
                note = nxt.value.value
            if note:
                notes[node.target.id] = note
    return notes


def help_of(cls, name: str) -> str:
    """The meaning of the field ``name`` of the config class ``cls``, on one line: its
    :func:`setting`'s help, else (a library config) what its source or :data:`LIBRARY_HELP` says."""
    field = {f.name: f for f in dataclasses.fields(cls)}[name]
    note = field.metadata.get("help") or _source_notes(cls).get(name) or LIBRARY_HELP.get((cls.__name__, name), "")
    return " ".join(note.replace("``", "").split())


def config_keys(cfg, prefix: str = "") -> list[tuple[str, str, str]]:
    """Every key ``--set`` takes for ``cfg``: ``(dotted key, current value as --set text,
    meaning)``, sections flattened in field order."""
    out = []
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            out += config_keys(value, f"{prefix}{f.name}.")
        else:
            out.append((f"{prefix}{f.name}", text(value), help_of(type(cfg), f.name)))
    return out


def format_keys(cfg) -> str:
    """The ``--list-keys`` listing: ``key = value`` and its whole meaning, one key a line."""
    rows = config_keys(cfg)
    width = max(len(f"{k} = {v}") for k, v, _ in rows)
    return "\n".join((f"{k} = {v}".ljust(width) + f"   # {n}") if n else f"{k} = {v}" for k, v, n in rows)


def _quiet_stdout() -> None:
    """stdout was closed by its reader (piped into head): not an error; later writes go nowhere."""
    os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())


def print_keys(command: str, cfg) -> int:
    """``danceestim COMMAND --list-keys``: print the listing of ``cfg``; returns the exit status 0."""
    try:
        print(f"# danceestim {command}: the keys of --set KEY=VALUE, each with its value (the default unless --set "
              f"changed it) and meaning")
        print(format_keys(cfg), flush=True)
    except BrokenPipeError:
        _quiet_stdout()
    return 0


def print_config(cfg) -> int:
    """``--show-config``: print ``cfg`` as JSON; returns the exit status 0."""
    print(json.dumps(to_dict(cfg), indent=2))
    return 0
