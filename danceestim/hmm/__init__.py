"""Continuous left-to-right HMMs with full-covariance GMM emissions (paper eqs. 4-13).

Public API (outside scripts rely on these names):

* :class:`HMMParams`, :func:`from_probs`, :func:`to_probs`, :func:`pad_mixtures`,
  :func:`band_mask`
* inference (validated, jitted, broadcasting): :func:`log_likelihood`,
  :func:`final_state_posterior`, :func:`final_state_log_posterior`, :func:`posteriors`
* the Calculator's kernel (pure, traceable, one model and one sequence):
  :func:`score_final_states`, and batch-minor over many models and windows:
  :func:`score_final_states_many`
* the recursions over per-frame log-likelihoods (pure, traceable; every score and every
  E-step runs through them): :func:`filter` (log space), :func:`banded_forward` (its
  recursion, for any trailing batch layout), :func:`band_of` / :func:`band_into` (the
  band), :func:`scaled_forward_backward` (the E-step's)
* learning: :func:`baum_welch` (its building blocks ``learning.training_batch``,
  ``learning.em_steps``), :func:`fit_gradient` (and its parameterisation
  :class:`Unconstrained`, :func:`to_unconstrained`, :func:`from_unconstrained`),
  :data:`DEFAULT_COV_FLOOR`, :func:`channel_scale`, :func:`floor_covariance`
* initial values: :func:`init_paper`, :func:`init_left_to_right`, :func:`equal_size_clusters`
* validation: :func:`check_params`, :func:`check_obs_values`, :func:`check_scores_finite`

Checks at the boundary, pure functions inside. The entry points above are pure: one program,
no placement (``baum_welch`` without ``devices``), and given ``jax.Array`` inputs they copy
nothing back to the host and never wait for a result, so they run under
``jax.transfer_guard_device_to_host("disallow")`` and keep a GPU busy. Their shape and dtype
checks always run (they read no data). Their value checks (NaN/inf, magnitude, normalisation
and band of the parameters, finite scores) run on what is on the host already: NumPy arrays
and Python lists a user passes (for NumPy ``obs`` the scores are checked too). A ``jax.Array``
is trusted: a NaN in it gives NaN out. The boundaries check whatever they are given: the
:class:`~danceestim.estimator.StepEstimator` (``fit``, ``estimate``), the datasets and their
readers, the online estimator, the CLI, and the host-level ``baum_welch(devices=...)``
(which waits for its result anyway). To check device data yourself, call
:func:`check_params`, :func:`check_obs_values` or :func:`check_scores_finite` (each copies
the values to the host).

Where a batch runs is :mod:`danceestim.parallel`'s business (``baum_welch(devices=...)``, the
Calculator's ``tails_for_windows``); this package never chooses a device.

Modules: ``params`` (the pytree), ``filtering`` (the recursions), ``emissions`` (GMM
log-densities), ``inference``,
``learning`` (Baum-Welch), ``gradient`` (optax), ``init``; package-private ``_stats`` (the
leaf: floor, scale, safe log, logsumexp), ``_kernels`` (forward-backward, validation,
batching), ``_checks``, ``_batch``, ``_smallla``.
"""

from danceestim.hmm._checks import check_obs_values, check_params, check_scores_finite
from danceestim.hmm._stats import DEFAULT_COV_FLOOR, channel_scale, floor_covariance
from danceestim.hmm.filtering import (
    ScaledPosteriors,
    band_into,
    band_of,
    banded_forward,
    filter,
    scaled_forward_backward,
)
from danceestim.hmm.gradient import Unconstrained, fit_gradient, from_unconstrained, to_unconstrained
from danceestim.hmm.inference import (
    Posteriors,
    final_state_log_posterior,
    final_state_posterior,
    log_likelihood,
    posteriors,
    score_final_states,
    score_final_states_many,
)
from danceestim.hmm.init import equal_size_clusters, init_left_to_right, init_paper
from danceestim.hmm.learning import baum_welch
from danceestim.hmm.params import HMMParams, band_mask, from_probs, pad_mixtures, to_probs

__all__ = [
    "HMMParams",
    "band_mask",
    "from_probs",
    "to_probs",
    "pad_mixtures",
    "Posteriors",
    "log_likelihood",
    "final_state_posterior",
    "final_state_log_posterior",
    "posteriors",
    "score_final_states",
    "score_final_states_many",
    "filter",
    "banded_forward",
    "band_of",
    "band_into",
    "scaled_forward_backward",
    "ScaledPosteriors",
    "baum_welch",
    "DEFAULT_COV_FLOOR",
    "channel_scale",
    "floor_covariance",
    "init_paper",
    "init_left_to_right",
    "equal_size_clusters",
    "fit_gradient",
    "Unconstrained",
    "to_unconstrained",
    "from_unconstrained",
    "check_params",
    "check_obs_values",
    "check_scores_finite",
]
