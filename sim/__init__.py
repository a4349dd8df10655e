"""sim: MuJoCo MJX simulation of MS DanceR dancing with a synthetic human leader.

Public entry points: :func:`simulate`, :data:`SUBJECTS`, :class:`Subject`,
:func:`sample_subjects`. Depends on ``danceestim`` (Knowledge, the dataset type); never the
reverse.
"""

from sim.human import SUBJECTS, Subject, sample_subjects
from sim.rollout import simulate

__all__ = ["simulate", "SUBJECTS", "Subject", "sample_subjects"]
