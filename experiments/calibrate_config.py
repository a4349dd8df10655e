"""The settings of ``danceestim calibrate`` (:class:`CalibrationConfig`), apart from the search
(:mod:`experiments.calibrate`) so the command line builds its options from these defaults
without loading NumPy or JAX.

Imports: the standard library and ``experiments.settings`` only.
"""

from __future__ import annotations

import dataclasses

from danceestim.experiments.settings import check_fields, setting

__all__ = ["CalibrationConfig", "SIGMA_MAX"]

SIGMA_MAX = 0.5
"""Largest refinement perturbation (unit cube): a wider one is no longer a search around the
parents (half its points would leave the cube on some axis and pile up on its faces when
clipped), which the coarse Latin-hypercube round does better."""


@dataclasses.dataclass(frozen=True)
class CalibrationConfig:
    """Settings of a calibration run (the defaults are the recorded run's)."""

    seed: int = setting(0, "calibration seed: the search's draws and the keys of its rounds and finalists' runs",
                        seed=True)
    report_seed: int = setting(1, "seed of the report, a paper-protocol run of A, B and the calibrated C (other "
                               "dances than the calibration's)", seed=True)
    coarse: int = setting(110, "candidates of the Latin-hypercube round", lo=1)
    refine: tuple[int, ...] = setting((45, 45, 45), "candidates of each refinement round (one entry per round)", lo=1,
                                      empty=True, repeats=True)
    refine_sigma: tuple[float, ...] = setting((0.08, 0.05, 0.03), "the refinement rounds' perturbation in the unit "
                                              f"cube, per round (each in (0, {SIGMA_MAX:g}])", lo=0.0, lo_open=True,
                                              empty=True, repeats=True)
    parents: int = setting(8, "the best candidates (smoothed score) refinement perturbs", lo=1)
    loop_train_trials: int = setting(15, "training trials of each paper sequence in the loop, V (the paper's 15; at "
                                     "least 2: V >= M = 2 and the NN's validation folds)", lo=2)
    loop_test_trials: int = setting(15, "test trials of each paper sequence in the loop (the paper's 15)", lo=1)
    loop_replicates: int = setting(1, "paper runs per candidate in the loop (the smoothing averages neighbours)", lo=1)
    final: int = setting(8, "finalists: the loop's best candidates, re-evaluated at the paper's counts", lo=1)
    final_seeds: int = setting(2, "fresh calibration keys each finalist is re-evaluated on", lo=1)
    final_replicates: int = setting(4, "paper runs per finalist and key", lo=1)
    train_trials: int = setting(15, "training trials of each paper sequence in the finals and the report (the "
                                "paper's 15; at least 2)", lo=2)
    test_trials: int = setting(15, "test trials of each paper sequence in the finals and the report (the paper's 15)",
                               lo=1)
    chunk_size: int = setting(256, "worlds per compiled MJX call (memory)", lo=1)

    def validate(self) -> CalibrationConfig:
        """Every setting's type and range, and the combinations the search needs, before any work:
        a refinement round per sigma, sigma in (0, :data:`SIGMA_MAX`], no more parents than
        candidates of the coarse round (the first refinement's parents are drawn from them), no
        more finalists than candidates of the whole loop (they are the loop's best)."""
        check_fields(self)
        if self.report_seed == self.seed:
            raise ValueError("report_seed must differ from seed: the report is made on other dances than the fit")
        if len(self.refine) != len(self.refine_sigma):
            raise ValueError(f"refine and refine_sigma need one entry per round, got {self.refine} and "
                             f"{self.refine_sigma}")
        for s in self.refine_sigma:
            if s > SIGMA_MAX:
                raise ValueError(f"refine_sigma = {s:g} is wider than {SIGMA_MAX:g} (the unit cube's half width): a "
                                 f"refinement perturbs the best candidates locally; search widely with --coarse")
        if self.refine and self.parents > self.coarse:
            raise ValueError(f"parents = {self.parents} is more than the coarse round's {self.coarse} candidates, "
                             f"which the first refinement round's parents are chosen from")
        loop = self.coarse + sum(self.refine)
        if self.final > loop:
            raise ValueError(f"final = {self.final} is more than the loop's {loop} candidates (coarse + refine), "
                             f"which the finalists are chosen from")
        return self
