"""The axis names used in every shape annotation of ``danceestim`` and ``sim`` (jaxtyping).

Signatures carry shapes as jaxtyping annotations, e.g. ``Float[Array, "*batch T D"]``; the
test suite runs with jaxtyping's runtime checks on (``--jaxtyping-packages`` in
``pyproject.toml``), so a wrong shape fails a test. One vocabulary everywhere:

=========  ==========================================================================
name       meaning
=========  ==========================================================================
``*batch`` any leading batch axes (broadcast NumPy-style between models and data)
``*P``     batch axes of a set of models (e.g. ``12`` transitions, ``S 12`` per subject)
``B``      windows (observation sequences) scored or decided in one call
``V``      training sequences (windows) per model
``T``      time: segments of a window (the paper's T), or frames of a sequence
``N``      HMM states
``M``      mixture components per state
``D``      features (6 F/T channels: Fx Fy Fz Mx My Mz)
``K``      candidate next steps of a previous step (padded to the largest, 3)
``S``      subjects (leaders); never "samples"
``R``      recorded dances (rollouts) of a dataset
``F``      force/torque samples of a dance (padded)
``W``      simulated worlds (dances) in one batch
``J``      band width of the transition matrix, ``max_jump + 1``
``nL``     a grid of L values; ``nk`` a grid of kappa values
=========  ==========================================================================

``ArrayLike`` is what public entry points accept for arrays (a JAX or NumPy array); the
kernels that run under ``jit`` take ``jax.Array``.
"""

from __future__ import annotations

import jax
import numpy as np

__all__ = ["ArrayLike"]

ArrayLike = jax.Array | np.ndarray
