"""Continuous left-to-right HMMs with full-covariance GMM emissions (paper eqs. 4-13).

Public API (outside scripts rely on these names):

* :class:`HMMParams`, :func:`from_probs`, :func:`to_probs`
* :func:`log_likelihood`, :func:`final_state_posterior`, :func:`final_state_log_posterior`,
  :func:`posteriors`
* :func:`baum_welch`, :func:`fit_gradient`
* :func:`init_paper`, :func:`init_left_to_right`
"""

from danceestim.hmm.params import HMMParams, band_mask, from_probs, to_probs
from danceestim.hmm.inference import (
    Posteriors,
    final_state_log_posterior,
    final_state_posterior,
    log_likelihood,
    posteriors,
)
from danceestim.hmm.learning import DEFAULT_COV_FLOOR, baum_welch
from danceestim.hmm.init import equal_size_clusters, init_left_to_right, init_paper
from danceestim.hmm.gradient import fit_gradient

__all__ = [
    "HMMParams",
    "band_mask",
    "from_probs",
    "to_probs",
    "Posteriors",
    "log_likelihood",
    "final_state_posterior",
    "final_state_log_posterior",
    "posteriors",
    "baum_welch",
    "DEFAULT_COV_FLOOR",
    "init_paper",
    "init_left_to_right",
    "equal_size_clusters",
    "fit_gradient",
]
