"""danceestim: HMM-based dance step estimation for a dance partner robot.

Implements Takeda, Hirata and Kosuge (IEEE Trans. Ind. Electron., 2007): the Knowledge of
waltz steps and transition rules, the Feature Extractor, the Calculator (continuous
left-to-right GMM-HMMs, :mod:`danceestim.hmm`) and the Evaluator (kappa / STOP).

This package never imports mujoco; the simulator lives in the separate ``sim`` package.
"""

import os as _os

# jax 0.10.x on small CPU machines can deadlock (all threads idle in futex) when EM is vmapped
# over several models; the concurrency-optimised scheduler was the trigger where it was seen.
# Applied only if jax has not been initialised yet and the user did not choose otherwise.
_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler=false"
if "xla_cpu_enable_concurrency_optimized_scheduler" not in _os.environ.get("XLA_FLAGS", ""):
    _os.environ["XLA_FLAGS"] = (_os.environ.get("XLA_FLAGS", "") + " " + _FLAG).strip()

from danceestim import hmm  # noqa: E402
from danceestim.knowledge import (  # noqa: E402
    N_TRANSITIONS,
    PAPER_SEQUENCES,
    STOP,
    WALTZ,
    Outcome,
    Step,
    Transition,
    check_sequence,
    successors,
    transition_index,
)

__version__ = "0.1.0"

__all__ = [
    "hmm",
    "Step",
    "STOP",
    "Outcome",
    "Transition",
    "WALTZ",
    "N_TRANSITIONS",
    "PAPER_SEQUENCES",
    "successors",
    "transition_index",
    "check_sequence",
]
