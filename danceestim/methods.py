"""Every estimation method by name, where all of them are visible.

``METHODS[name](**options)`` has ``fit(dataset)`` and ``predict(dataset, table)``:
``"hmm"`` the paper's HMM Step Estimator, ``"nn"`` and ``"rules"`` the paper's baselines.
"""

from __future__ import annotations

from danceestim.baselines import NeuralNetwork, ThresholdRules
from danceestim.estimator import StepEstimator

__all__ = ["METHODS"]



class _Methods(dict):
    """A dict whose unknown names are a ``KeyError`` listing the known ones."""

    def __missing__(self, name):
        raise KeyError(f"unknown method {name!r}; the methods are {', '.join(sorted(self))}")


METHODS = _Methods(hmm=StepEstimator, nn=NeuralNetwork, rules=ThresholdRules)
"""Every method by name: ``METHODS[name]()`` has ``fit(dataset)`` and ``predict(dataset, table)``."""
