"""sim: MuJoCo MJX simulation of MS DanceR dancing with a synthetic human leader.

Public entry points: :func:`simulate` (and its first step, :func:`plan_worlds`, which returns
a :class:`WorldPlan`), :data:`SUBJECTS`, :class:`Subject`, :func:`sample_subjects`. Depends
on ``danceestim`` (Knowledge, the dataset type); never the reverse.
"""

from sim.human import SUBJECTS, Subject, sample_subjects
from sim.rollout import WorldPlan, plan_worlds, simulate

__all__ = ["simulate", "plan_worlds", "WorldPlan", "SUBJECTS", "Subject", "sample_subjects"]
