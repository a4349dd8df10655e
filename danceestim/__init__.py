"""danceestim: HMM-based dance step estimation for a dance partner robot.

Implements Takeda, Hirata and Kosuge (IEEE Trans. Ind. Electron., 2007): the Knowledge of
waltz steps and transition rules, the Feature Extractor, the Calculator (continuous
left-to-right GMM-HMMs, :mod:`danceestim.hmm`) and the Evaluator (kappa / STOP).

The library never imports mujoco: the simulator, ``danceestim.sim`` (the ``sim/`` folder), and
the experiments, ``danceestim.experiments`` (``experiments/``), are subpackages that
``import danceestim`` does not load.

Importing it changes no global state (no environment variables, no JAX flags). A script or
notebook calls :func:`setup` first, before anything runs JAX, as the CLI does: one host device
per core, XLA's scheduler flag and the persistent compilation cache
(:mod:`danceestim.runtime`)::

    import danceestim
    danceestim.setup()
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from danceestim.runtime import Setup, setup

# Names are imported on first use: ``import danceestim`` (and so the ``danceestim`` command and
# ``python -m danceestim.experiments.cli``) loads no JAX, so the CLI installs its Ctrl-C /
# SIGTERM handling before any heavy import can swallow a signal.
_KNOWLEDGE = ("N_TRANSITIONS", "PAPER_SEQUENCES", "STOP", "WALTZ", "Decision", "Outcome", "Step", "Transition",
              "check_sequence", "successors", "transition_index")

if TYPE_CHECKING:
    from danceestim import hmm
    from danceestim.knowledge import (
        N_TRANSITIONS,
        PAPER_SEQUENCES,
        STOP,
        WALTZ,
        Decision,
        Outcome,
        Step,
        Transition,
        check_sequence,
        successors,
        transition_index,
    )


def __getattr__(name: str):
    if name == "hmm":
        return importlib.import_module("danceestim.hmm")
    if name in _KNOWLEDGE:
        value = getattr(importlib.import_module("danceestim.knowledge"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'danceestim' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))


# Every saved result carries this version (experiments.runs), so a rerun never mixes results of
# another engine or another file format. Bump it when the numbers or a file format change, even
# by round-off.
__version__ = "0.1.4"

__all__ = [
    "setup",
    "Setup",
    "hmm",
    "Step",
    "STOP",
    "Decision",
    "Outcome",
    "Transition",
    "WALTZ",
    "N_TRANSITIONS",
    "PAPER_SEQUENCES",
    "successors",
    "transition_index",
    "check_sequence",
]
