import numpy as np
import pytest

from danceestim import PAPER_SEQUENCES, STOP, WALTZ, Step, check_sequence, successors, transition_index
from danceestim import knowledge as kn


def test_rules_and_sequences():
    assert len(WALTZ) == 12 and len(set(WALTZ)) == 12
    used = set()
    for seq in PAPER_SEQUENCES.values():
        check_sequence(seq)
        used |= {(a, b) for a, b in zip(seq[:-1], seq[1:])}
    assert used == {(t.prev, t.next) for t in WALTZ}  # the two sequences execute every rule
    assert successors("CCL") == (Step.NT, Step.ST, Step.CCR)
    assert all(2 <= len(successors(s)) <= 3 for s in Step)
    assert transition_index(Step.ST, Step.RT) == 11
    assert Step.NT.full_name == "natural turn" and int(STOP) == -1


def test_bad_steps():
    with pytest.raises(ValueError, match="unknown step"):
        Step.parse("FOX")
    with pytest.raises(ValueError, match="breaks the waltz rules"):
        transition_index("CCL", "RT")
    with pytest.raises(ValueError, match="breaks the waltz rules"):
        check_sequence(["NT", "RT"])


def test_trajectories_continuous_and_plausible():
    for s in Step:
        start = np.asarray(kn.step_pose(int(s), 0.0))
        np.testing.assert_allclose(start, 0.0, atol=1e-7)
        end = np.asarray(kn.step_pose(int(s), 1.0))
        g = kn.STEP_GEOMETRY[s]
        np.testing.assert_allclose(end, [g.dx, g.dy, g.turn], atol=1e-5)
        # zero velocity at both ends (minimum-jerk time law): chaining is C1
        for phi in (0.0, 1.0):
            h = 1e-3
            a = np.asarray(kn.step_pose(int(s), min(max(phi - h, 0), 1)))
            b = np.asarray(kn.step_pose(int(s), min(max(phi + h, 0), 1)))
            assert np.abs(b - a).max() < 1e-4
    assert kn.STEP_GEOMETRY[Step.NT].turn < 0 < kn.STEP_GEOMETRY[Step.RT].turn
    assert kn.STEP_GEOMETRY[Step.CCL].turn == 0 == kn.STEP_GEOMETRY[Step.CCR].turn
    poses = kn.sequence_start_poses(PAPER_SEQUENCES["sequence1"])
    assert poses.shape == (10, 3)
    # follower faces the leader at the hold distance
    f = np.asarray(kn.follower_pose(np.array([1.0, 2.0, 0.5])))
    np.testing.assert_allclose(np.hypot(f[0] - 1, f[1] - 2), kn.HOLD_DISTANCE, rtol=1e-6)
    np.testing.assert_allclose(f[2] - 0.5, np.pi, rtol=1e-6)
