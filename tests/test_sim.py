"""The MJX simulation against native MuJoCo, physics sanity, subjects, the plan, the package's layout and bad
inputs."""

import ast
import dataclasses
import importlib.resources
import pathlib

import jax
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from danceestim import PAPER_SEQUENCES, Step, sim
from danceestim.data import Dataset
from danceestim.experiments import runs
from danceestim.features import extract_windows
from danceestim.knowledge import STEP_GEOMETRY, measure_duration, sequence_start_poses, step_pose, successors
from danceestim.metrics import lead_forces
from danceestim.sim import closed_loop, controller, human, parallel, physics, rollout, simulation
from danceestim.sim import plan as planning
from danceestim.sim.model import ASSET, Geometry, for_mjx, geometry, ids, mj_model, mjx_model

# MJX runs in float32, native MuJoCo in float64: on a ~300 N signal (the upper body's weight
# in Fz) float32 round-off accumulated over thousands of steps gave ~1e-3 N here; 2e-2 leaves
# margin while still catching any modelling difference (those are >= 1 N).
PARITY_ATOL = 2e-2

# One MJX step against one native mj_step, from the same state: only float32 (MJX) against
# float64 (MuJoCo) round-off separates them (eps 1.2e-7), nothing accumulates, so MJX's own
# forward_test tolerance, 1e-5 relative, applies. For the F/T reading it is relative to the
# reading's magnitude, not to each component's: a component near 0 N inherits the round-off of
# the ~300 N ones it is rotated and summed from (measured: 3e-5 N off on a 6e-3 N Fy).
STEP_TOL = 1e-5

SHORT = [["CCL", "NT"]]

# Worlds per compiled MJX call in the larger simulations here: the width every smaller
# simulation is padded to (sim.simulation.chunk_width), so with equal recorded lengths they all
# run one compiled program (the results depend on the width only through float32 round-off).
WIDTH = simulation.MIN_CHUNK_WIDTH


def test_one_mjx_step_matches_mj_step():
    """``physics.mjx_step`` (MJX's stages, on the rollout's model) is ``mujoco.mj_step``: qpos,
    qvel and the F/T reading after one step from a random state, servo command and push."""
    m = mj_model()
    rng = np.random.default_rng(1)
    d = mujoco.MjData(m)
    d.qpos[:] = rng.uniform(-1.0, 1.0, m.nq)  # x, y (m), yaw (rad)
    d.qvel[:] = rng.uniform(-0.5, 0.5, m.nv)
    d.ctrl[:] = rng.uniform(-0.3, 0.3, m.nu)  # velocity servo commands (some hit the force limit)
    d.xfrc_applied[ids(m)["upper"]] = rng.uniform(-30.0, 30.0, 6)  # N and N m on the upper body
    after = jax.jit(physics.mjx_step)(mjx_model(), mjx.put_data(for_mjx(m), d))
    mujoco.mj_step(m, d)
    assert np.abs(d.qvel).max() > 0.1 and np.abs(d.sensordata[:2]).max() > 5.0  # a non-trivial step
    for name in ("qpos", "qvel"):
        np.testing.assert_allclose(np.asarray(getattr(after, name)), getattr(d, name), rtol=STEP_TOL, atol=STEP_TOL,
                                   err_msg=name)
    for part in (slice(0, 3), slice(3, 6)):  # force (N), torque (N m)
        want = d.sensordata[part]
        np.testing.assert_allclose(np.asarray(after.sensordata[part]), want, rtol=0.0,
                                   atol=STEP_TOL * np.abs(want).max(), err_msg=f"sensordata[{part}]")


def test_mjx_options_leave_mujoco_unchanged():
    """``for_mjx``'s options (sparse Jacobian; no implicit Euler damping, the model has none)
    change nothing MuJoCo computes: 300 native steps are bit for bit the same."""
    m = mj_model()
    fast = for_mjx(m)
    assert fast.opt.jacobian == mujoco.mjtJacobian.mjJAC_SPARSE and not np.any(m.dof_damping)
    assert fast.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_EULERDAMP and m.opt.jacobian != fast.opt.jacobian
    runs = []
    for model in (m, fast):
        d = mujoco.MjData(model)
        out = []
        for i in range(300):
            d.ctrl[:] = 0.3 * np.sin(0.01 * i + np.arange(3))
            d.xfrc_applied[ids(model)["upper"]] = 20.0 * np.cos(0.02 * i + np.arange(6))
            mujoco.mj_step(model, d)
            out.append(np.concatenate([d.qpos, d.qvel, d.sensordata]))
        runs.append(np.array(out))
    np.testing.assert_array_equal(runs[0], runs[1])


def test_mjx_matches_native_mj_step():
    key = jax.random.key(3)
    a = sim.simulate(["B"], SHORT, 1, key=key, decimate=1)
    b = sim.simulate(["B"], SHORT, 1, key=key, decimate=1, backend="native")
    assert a.forces.shape == b.forces.shape and a.rate_hz == 1000.0
    n = int(a.n_samples[0])
    np.testing.assert_allclose(a.forces[0, :n], b.forces[0, :n], atol=PARITY_ATOL)
    assert np.abs(a.forces[0, :n, :2]).max() > 5.0  # the lead is really there


_ROLLOUT_PROGRAMS: list[str] = []  # open-loop rollout programs built (compiled or loaded) in this process


def _on_compile(event: str, duration: float, **kw) -> None:
    if runs.BACKEND_COMPILE in event and "_rollout_batch_impl" in str(kw.get("fun_name")):
        _ROLLOUT_PROGRAMS.append(str(kw.get("fun_name")))


jax.monitoring.register_event_duration_secs_listener(_on_compile)  # (JAX has no public way to remove one)


def test_small_simulations_share_one_compiled_program():
    widths = {r: simulation.chunk_width(r, 256) for r in (1, 8, 9, 11, 16, 17, 33, 90, 256, 300)}
    assert widths == {1: 8, 8: 8, 9: 10, 11: 12, 16: 16, 17: 20, 33: 40, 90: 96, 256: 256, 300: 256}
    assert simulation.chunk_width(6, 4) == 4 and simulation.chunk_width(3, 256, n_devices=3) == 9
    for r in range(1, 300):
        w = simulation.chunk_width(r, 1000)
        assert r <= w and (w == simulation.MIN_CHUNK_WIDTH or w < 1.25 * r), (r, w)
    key = jax.random.key(5)
    one = sim.simulate(["A"], SHORT, 1, key=key)
    built = len(_ROLLOUT_PROGRAMS)
    five = sim.simulate(["A"], SHORT, 5, key=key)
    assert one.forces.shape[1] == five.forces.shape[1]  # the same recorded length
    assert len(_ROLLOUT_PROGRAMS) == built  # and the same padded width: no program built for the second
    np.testing.assert_array_equal(one.forces[0], five.forces[0])  # trial 0 is the same world, in the same program


@pytest.mark.slow
def test_determinism_per_seed():
    a = sim.simulate(["A", "C"], SHORT, 2, key=jax.random.key(7))
    b = sim.simulate(["A", "C"], SHORT, 2, key=jax.random.key(7))
    c = sim.simulate(["A", "C"], SHORT, 2, key=jax.random.key(8))
    np.testing.assert_array_equal(a.forces, b.forces)
    assert not np.allclose(a.forces, c.forces)
    assert list(a.subject) == [0, 0, 1, 1] and list(a.trial) == [0, 1, 0, 1]


def test_sensor_reads_a_static_push():
    """A constant 20 N push on the upper body of a robot held still: F/T reads the push
    (opposite sign: the wrench the base exerts on the upper body) plus its weight."""
    m = mj_model()
    d = mujoco.MjData(m)
    upper = ids(m)["upper"]
    push = np.array([20.0, -5.0, 0.0, 0.0, 0.0, 3.0])
    d.xfrc_applied[upper] = push
    for _ in range(500):
        d.ctrl[:] = 0.0
        mujoco.mj_step(m, d)
    weight = m.body_subtreemass[upper] * 9.81
    yaw = d.qpos[2]  # the servo yields slowly to the twist: compare in the world frame
    c, s = np.cos(yaw), np.sin(yaw)
    f = d.sensordata[:3]
    world = np.array([c * f[0] - s * f[1], s * f[0] + c * f[1], f[2]])
    np.testing.assert_allclose(world, [-20.0, 5.0, weight], atol=0.05)
    np.testing.assert_allclose(d.sensordata[5], -3.0, atol=0.05)


def _windows(ds, prev, nxt, t_effective=0.4, n_segments=4):
    tab = ds.transitions()
    sel = tab.select((tab.prev == prev) & (tab.next == nxt))
    return extract_windows(ds.forces, ds.n_samples, sel.rollout, sel.boundary, t_effective=t_effective,
                           n_segments=n_segments, rate_hz=ds.rate_hz)


@pytest.mark.slow
def test_leads_differ_and_novice_varies_more():
    seqs = [["CCL", "CCR", "CCL"], ["CCL", "CCR", "RT"]]
    ds = sim.simulate(["A", "C"], seqs, 8, key=jax.random.key(11), chunk_size=WIDTH, progress=False)
    spread, apart = {}, {}
    for s, name in enumerate(ds.subject_names):
        sub = ds.select(ds.subject == s)
        w_ccl = _windows(sub, Step.CCR, Step.CCL)
        w_rt = _windows(sub, Step.CCR, Step.RT)
        assert len(w_ccl) == len(w_rt) == 8
        gap = np.linalg.norm(w_ccl.mean(0) - w_rt.mean(0))
        within = 0.5 * (np.linalg.norm(w_ccl.std(0)) + np.linalg.norm(w_rt.std(0)))
        if name == "A":
            assert gap > 2 * within, (gap, within)  # experienced leads are clearly distinct
        # trial-to-trial spread of the instantaneous lead at the boundary (20 ms mean)
        inst = [_windows(sub, Step.CCR, n, t_effective=0.02, n_segments=1)[:, 0] for n in (Step.CCL, Step.RT)]
        spread[name] = 0.5 * sum(np.linalg.norm(x.std(0)) for x in inst)
        apart[name] = np.linalg.norm(inst[0].mean(0) - inst[1].mean(0)) / spread[name]
    # Measured (seed 11): instantaneous spread 10.5 N for A, 15.1 N for C; the two leads' mean
    # gap over that spread 3.6 for A (apart), 0.6 for C (overlapping, Fig. 13).
    assert spread["C"] > 1.3 * spread["A"], spread
    assert apart["A"] > 2.0 and apart["C"] < 1.0, apart


@pytest.mark.slow
def test_lead_forces_have_the_papers_magnitudes():
    """Sec. V-C, Figs. 12/13: the novice's instantaneous Fy at the boundary lies in the paper's
    30-60 N for both CCR transitions, the two overlapping; the experienced A's two are apart.
    (Measured, seeds 21 and 22, 12 trials, the calibrated C: C CCR->CCL median 40-46 N, 5-95 %
    30-58 N; CCR->RT median 37-39 N, 30-50 N; A CCR->CCL 30-49 N, CCR->RT 12-20 N.)"""
    ds = sim.simulate(["A", "C"], [PAPER_SEQUENCES["sequence1"]], 12, key=jax.random.key(21), chunk_size=WIDTH,
                      progress=False)
    lf = lead_forces(ds)
    ccl, rt = lf["C"]["CCR->CCL"], lf["C"]["CCR->RT"]
    assert ccl["n"] == rt["n"] == 12
    for e in (ccl, rt):
        assert 30.0 <= e["fy_median"] <= 60.0, e["fy_range"]
        assert 20.0 <= e["fy_range"][0] and e["fy_range"][1] <= 75.0, e["fy_range"]
    assert ccl["fy_range"][0] < rt["fy_median"] < ccl["fy_range"][1]  # overlapping leads
    assert rt["fy_range"][0] < ccl["fy_median"] < rt["fy_range"][1]
    a_ccl, a_rt = lf["A"]["CCR->CCL"], lf["A"]["CCR->RT"]
    assert a_rt["fy_range"][1] < a_ccl["fy_range"][0], (a_ccl["fy_range"], a_rt["fy_range"])  # apart
    assert a_ccl["fy_median"] > 30.0


def test_sample_subjects():
    """Each parameter interpolates C (skill 0) to A (skill 1), times a +-10 % individual
    factor (exp(0.1 z): 5 sigma is exp(0.5)); the arms and tempo are not varied."""
    skill = np.linspace(0, 1, 5)
    pop = sim.sample_subjects(jax.random.key(0), 5, skill=skill)
    assert len(pop) == 5
    lo, hi = sim.SUBJECTS["C"], sim.SUBJECTS["A"]
    for p, sk in zip(pop, skill):
        for f in human.PARAMETERS:
            want = getattr(lo, f) + sk * (getattr(hi, f) - getattr(lo, f))
            got = getattr(p, f)
            if f in ("stiffness", "damping", "tempo_bpm"):
                assert got == pytest.approx(want), f
            elif f == "distinctness":
                assert min(1.0, want * np.exp(-0.5)) <= got <= min(1.0, want * np.exp(0.5)), f
            else:  # every default subject's value is >= 0
                assert want * np.exp(-0.5) <= got <= want * np.exp(0.5), (f, got, want)
    again = sim.sample_subjects(jax.random.key(0), 5, skill=skill)
    assert pop == again
    with pytest.raises(ValueError, match="skill"):
        sim.sample_subjects(jax.random.key(0), 2, skill=2.0)


def test_every_dance_starts_with_a_lead_in():
    """Each dance first dances a lead-in measure (a legal predecessor of its first step),
    recorded before ``boundaries[0]`` and not one of its transitions: the first evaluated
    transition is steps[0] -> steps[1], and the robot enters steps[0] already dancing (moving,
    led), not from rest as it stands at t = 0."""
    seqs = [["CCL", "NT"], ["NT", "NT", "ST"]]
    plan = sim.plan_worlds(["A"], seqs, 2, key=jax.random.key(4))
    ds = sim.simulate(["A"], seqs, 2, key=jax.random.key(4))  # padded to WIDTH, the sequences of the leads test
    assert ds.n_rollouts == 2 * len(seqs) == 4
    assert ds.meta["lead_in"] == {"measures": 1, "steps": [int(Step.CCR), int(Step.CCL)]}
    assert ds.meta["sim_version"] == sim.SIM_VERSION
    for w in range(ds.n_rollouts):
        lead_in, first = Step(int(plan.trials.lead_in[w])), Step(int(ds.steps[w, 0]))
        assert first in successors(lead_in)
        measure = float(plan.trials.start_times[w, 1] - plan.trials.start_times[w, 0])
        assert ds.boundaries[w, 0] == round(measure * ds.rate_hz) > 0  # one measure of lead-in
        # the leader's plan: the lead-in from its start pose ends where the first step starts
        tp = jax.tree.map(lambda x: x[w], plan.trials)
        np.testing.assert_allclose(human.leader_pose(tp, 0.0), tp.lead_in_pose, atol=1e-6)
        np.testing.assert_allclose(human.leader_pose(tp, tp.start_times[0]), tp.start_poses[0], atol=1e-5)
        # recorded: the lead into the first step peaks in the last 0.4 s before boundaries[0]
        b0 = int(ds.boundaries[w, 0])
        assert np.hypot(ds.forces[w, b0 - 40: b0, 0], ds.forces[w, b0 - 40: b0, 1]).max() > 20.0
    tab = ds.transitions()
    assert len(tab) == 2 * ((2 - 1) + (3 - 1))  # no lead-in transition in the table (2 trials)
    first_rows = tab.index == 0
    np.testing.assert_array_equal(tab.prev[first_rows], ds.steps[:, 0])
    np.testing.assert_array_equal(tab.boundary[first_rows], ds.boundaries[:, 1])
    # steady dancing: the robot's speed entering steps[0] is like entering steps[1], not zero
    tp = jax.tree.map(lambda x: x[0], plan.trials)
    t0, t1 = (int(round(float(tp.start_times[k]) * 1000)) for k in (0, 1))
    n_blocks = t1 // 10 + 1  # recorded samples up to just past t1 (the rollout's later steps are not read)
    qvel = np.zeros((n_blocks * 10, 3))  # every 1 kHz physics step
    physics.rollout_native(tp, plan.noise_keys[0], n_blocks=n_blocks, decimate=10, qvel_out=qvel)
    speed = np.hypot(qvel[:, 0], qvel[:, 1])
    assert speed[0] < 1e-3  # it starts from rest, one measure before the dance
    assert speed[t0] > 0.01 and 1 / 3 < speed[t0] / speed[t1] < 3, (speed[0], speed[t0], speed[t1])


def test_bad_inputs():
    key = jax.random.key(0)
    with pytest.raises(ValueError, match="unknown subject"):
        sim.simulate(["Z"], SHORT, 1, key=key)
    with pytest.raises(ValueError, match="must be >= 0"):
        sim.simulate([dataclasses.replace(sim.SUBJECTS["A"], amp_std=-0.1)], SHORT, 1, key=key)
    with pytest.raises(ValueError, match="not finite"):
        sim.simulate([dataclasses.replace(sim.SUBJECTS["A"], lead_gain=float("nan"))], SHORT, 1, key=key)
    with pytest.raises(ValueError, match="breaks the waltz rules"):
        sim.simulate(["A"], [["CCL", "RT"]], 1, key=key)
    with pytest.raises(ValueError, match="n_trials"):
        sim.simulate(["A"], SHORT, 0, key=key)
    with pytest.raises(ValueError, match="backend"):
        sim.simulate(["A"], SHORT, 1, key=key, backend="gpu")


@pytest.mark.slow
def test_dataset_save_load_round_trip(tmp_path):
    ds = sim.simulate(["A", "C"], SHORT, 2, key=jax.random.key(5))  # the determinism test's program
    ds.save(tmp_path / "d.npz")
    back = Dataset.load(tmp_path / "d.npz")
    np.testing.assert_array_equal(back.forces, ds.forces)
    np.testing.assert_array_equal(back.boundaries, ds.boundaries)
    assert back.subject_names == ds.subject_names and back.rate_hz == ds.rate_hz and back.meta == ds.meta
    assert len(back.transitions()) == 4


def _edited_mjcf(**edits: tuple[str, str]) -> str:
    xml = importlib.resources.files("danceestim.sim").joinpath("assets", ASSET).read_text()
    for old, new in edits.values():
        assert xml.count(old) == 1, old
        xml = xml.replace(old, new)
    return xml


def test_default_geometry_is_the_mjcf():
    """The packaged model: hold site 0.20 m in front, 0.15 + 0.45 + 0.80 m high; the torso's
    centre 0.15 + 0.45 + 0.65 m high; the arms' rotational lever (0.2 m)^2."""
    g = geometry()
    np.testing.assert_allclose([g.hold_offset, g.hold_height, g.upper_com_height, g.rot_stiffness_arm],
                               [0.20, 1.40, 1.25, 0.04], rtol=1e-12)
    assert geometry() is g  # computed once


def test_geometry_follows_the_mjcf():
    """Move the hold site and the torso in the MJCF: the geometry read from the compiled model
    follows, and the controller with it acts at the edited model's own hold site and upper-body
    centre of mass (as MuJoCo places them)."""
    xml = _edited_mjcf(hold=('<site name="hold" pos="0.20 0 0.80"', '<site name="hold" pos="0.30 0 0.70"'),
                       torso=('fromto="0 0 0.20 0 0 1.10"', 'fromto="0 0 0.10 0 0 0.90"'))
    m = mujoco.MjModel.from_xml_string(xml)
    g = Geometry.from_model(m)
    np.testing.assert_allclose([g.hold_offset, g.hold_height, g.upper_com_height, g.rot_stiffness_arm],
                               [0.30, 1.30, 1.10, 0.09], rtol=1e-12)
    assert g != geometry()

    pose, vel = np.array([0.3, -0.2, 0.7]), np.array([0.1, 0.05, -0.3])
    hand_pose, hand_vel = pose + np.array([0.04, -0.03, 0.1]), vel + np.array([0.02, 0.01, 0.2])
    k, c = 1500.0, 120.0
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = pose, vel
    mujoco.mj_forward(m, d)
    hold = d.site_xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "hold")]
    com = d.xipos[ids(m)["upper"]]
    np.testing.assert_allclose(controller.hold_point(np, g, pose), hold[:2], atol=1e-12)
    w = controller.coupling_wrench(np, g, hand_pose, hand_vel, pose, vel, k, c, com)
    tau_hands = g.rot_stiffness_arm * (k * (hand_pose[2] - pose[2]) + c * (hand_vel[2] - vel[2]))
    assert w[2] == 0.0 and np.abs(w[:2]).max() > 10.0
    # xfrc_applied acts at the centre of mass: the hold-site force's moment about it
    np.testing.assert_allclose(w[3:], np.cross(hold - com, w[:3]) + [0.0, 0.0, tau_hands], atol=1e-9)
    # the rollout's control puts the centre of mass where MuJoCo has it
    wrench, _ = physics.control(np, g, hand_pose, hand_vel, pose, vel, pose, vel, np.zeros(6), k, c)
    np.testing.assert_allclose(wrench, w, atol=1e-9)


def test_geometry_refuses_what_the_controller_cannot_model():
    off_axis = _edited_mjcf(hold=('<site name="hold" pos="0.20 0 0.80"', '<site name="hold" pos="0.20 0.05 0.80"'))
    with pytest.raises(ValueError, match="hold site"):
        Geometry.from_model(mujoco.MjModel.from_xml_string(off_axis))
    no_site = _edited_mjcf(hold=('<site name="hold"', '<site name="grip"'))
    with pytest.raises(ValueError, match="no site named 'hold'"):
        Geometry.from_model(mujoco.MjModel.from_xml_string(no_site))


def _lead_tables():
    """Per step, from the Knowledge: the direction a step starts moving in (its pose 5 % in),
    its turn's sign, and the vague lead out of it (the mean over its candidate successors)."""
    def start_dir(step):
        p = np.asarray(step_pose(int(step), 0.05))[:2]
        return p / np.linalg.norm(p) if np.linalg.norm(p) > 0 else np.array([1.0, 0.0])

    init_dir = np.stack([start_dir(s) for s in Step]).astype(np.float32)
    turn_sign = np.sign([STEP_GEOMETRY[s].turn for s in Step]).astype(np.float32)
    cands = [[int(n) for n in successors(p)] for p in Step]
    vague_dir = np.stack([init_dir[c].mean(0) for c in cands]).astype(np.float32)
    vague_twist = np.array([turn_sign[c].mean() for c in cands], np.float32)
    return init_dir, turn_sign, vague_dir, vague_twist


def _reference_trial(key, s, steps, k_max):
    """One trial's parameters computed on their own, one scalar draw at a time in NumPy (the
    model of ``sim.human``'s docstring, written out a second time): the lead-in measure (every
    start time one measure later, the lead-in's own boundary led), the step's own lead
    (``distinctness`` of it, with its intent strength) and the vague lead (the mean of the
    candidates' leads). ``human.draw_trial`` and ``plan_worlds`` share
    ``human.trials_from_normals``; this pins that shared arithmetic (formulas, float64/float32
    steps) to an independent statement of it."""
    init_dir, turn_sign, vague_dirs, vague_twists = _lead_tables()
    n = len(steps)
    k_tempo, k_lag, k_amp, k_dir, k_jit = jax.random.split(key, 5)
    tempo = max(s.tempo_bpm + s.tempo_std * float(jax.random.normal(k_tempo)), 0.5 * s.tempo_bpm)
    dur = measure_duration(tempo)
    padded = list(steps) + [steps[-1]] * (k_max - n)
    starts = (np.minimum(np.arange(k_max + 1), n) + 1) * dur
    poses = sequence_start_poses(steps)
    poses = np.concatenate([poses, np.repeat(poses[-1:], k_max - n, 0)])
    lead_in = int(human.lead_in_step(steps[0]))
    assert Step(steps[0]) in successors(lead_in)  # a legal predecessor
    end = np.asarray(step_pose(lead_in, 1.0), np.float64)  # the lead-in ends at the origin
    c0, s0 = np.cos(end[2]), np.sin(end[2])
    start_pose = np.array([-c0 * end[0] - s0 * end[1], s0 * end[0] - c0 * end[1], -end[2]])
    nxt = np.array(padded + [padded[-1]], np.int64)
    prev = np.array([lead_in] + padded, np.int64)[: k_max + 1]
    ang = s.dir_std * np.asarray(jax.random.normal(k_dir, (k_max + 1,)))
    c, sn = np.cos(ang), np.sin(ang)

    def turned(v):
        return np.stack([c * v[:, 0] - sn * v[:, 1], sn * v[:, 0] + c * v[:, 1]], -1)

    intent_z = np.asarray(jax.random.normal(jax.random.fold_in(key, 5), (k_max + 1,)))
    intent = np.maximum(0.0, 1.0 + s.intent_std * intent_z)
    own_dir = turned(s.distinctness * init_dir[nxt]) * intent[:, None]
    vague_dir = turned((1 - s.distinctness) * vague_dirs[prev])
    amp = np.maximum(0.0, 1.0 + s.amp_std * np.asarray(jax.random.normal(k_amp, (k_max + 1,))))
    valid_b = np.arange(k_max + 1) < n
    lead_amp = np.where(valid_b, s.lead_gain * amp, 0.0)
    twist_amp = np.where(valid_b, s.twist_gain * amp, 0.0)
    jitter = s.jitter_std * np.asarray(jax.random.normal(k_jit, (k_max + 1,)))
    lag = s.lag_mean + s.lag_std * float(jax.random.normal(k_lag))
    f32 = lambda x: np.asarray(jax.numpy.asarray(x, np.float32))  # noqa: E731
    return human.TrialParams(
        steps=np.asarray(padded, np.int32), start_times=f32(starts), start_poses=f32(poses),
        lead_in=np.asarray(lead_in, np.int32), lead_in_pose=f32(start_pose),
        n_steps=np.asarray(n, np.int32), lag=f32(lag), lead_time=f32(s.lead_time), lead_amp=f32(lead_amp),
        lead_dir=f32(own_dir), twist=f32(twist_amp * (s.distinctness * turn_sign[nxt]) * intent),
        vague_dir=f32(vague_dir), vague_twist=f32(twist_amp * ((1 - s.distinctness) * vague_twists[prev])),
        intent_advance=f32(s.intent_advance), jitter=f32(jitter), stiffness=f32(s.stiffness),
        damping=f32(s.damping), sensor_noise=f32(s.sensor_noise),
    )


def _raw(key):
    return jax.random.key_data(key) if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key) else key


@pytest.mark.parametrize("subjects, sequences, n_trials, key", [
    (["A", "B", "C"], [["CCL", "NT"], ["CCL", "CCR", "CCL"], ["CCR", "RT", "CCL", "CCR"]], 2, jax.random.key(11)),
    ("population", [["CCL", "CCR", "CCL"], ["CCL", "NT"]], 2, jax.random.PRNGKey(5)),  # raw uint32 key
])
def test_plan_is_the_per_world_draw(subjects, sequences, n_trials, key):
    """The vectorised plan is, field by field and bit for bit, every world's own draw: keys
    ``fold_in(subject, sequence, trial)`` split into trial and noise keys, world ``w`` is
    ``human.draw_trial`` of its trial key (the per-world entry point) and both are the
    independent per-trial computation (:func:`_reference_trial`)."""
    if subjects == "population":
        subjects = sim.sample_subjects(jax.random.key(2), 3)
    plan = sim.plan_worlds(subjects, sequences, n_trials, key=key)
    seqs = [tuple(int(Step.parse(x)) for x in seq) for seq in sequences]
    k_max = max(map(len, seqs))
    w = 0
    for i, s in enumerate(plan.subjects):
        for j, seq in enumerate(seqs):
            for tr in range(n_trials):
                world_key = jax.random.fold_in(jax.random.fold_in(jax.random.fold_in(key, i), j), tr)
                k_trial, k_noise = jax.random.split(world_key)
                one = human.draw_trial(k_trial, s, seq, k_max)
                want = _reference_trial(k_trial, s, seq, k_max)
                for f in human.TrialParams._fields:
                    got = np.asarray(getattr(plan.trials, f)[w])
                    assert got.dtype == getattr(want, f).dtype, f
                    np.testing.assert_array_equal(got, np.asarray(getattr(one, f)), err_msg=f"world {w}: {f}")
                    np.testing.assert_array_equal(got, getattr(want, f), err_msg=f"world {w}: {f}")
                np.testing.assert_array_equal(np.asarray(_raw(plan.noise_keys[w])), np.asarray(_raw(k_noise)))
                assert (plan.subject[w], plan.sequence[w], plan.trial[w]) == (i, j, tr)
                w += 1
    assert plan.subject.shape == (w,) and plan.sequences == seqs


def test_rollout_is_a_facade_of_the_modules():
    """``sim.rollout`` defines nothing: each name it exports is the object of the module of its
    job (``SIM_VERSION``: the package's), and the package's lazy names are those objects too."""
    homes = (planning, physics, closed_loop, parallel, simulation)
    for name in rollout.__all__:
        home = sim if name == "SIM_VERSION" else next(m for m in homes if name in m.__all__)
        assert getattr(rollout, name) is getattr(home, name), name
    for name in sim.__all__:
        assert getattr(sim, name) is not None, name
    assert sim.simulate is simulation.simulate and sim.plan_worlds is planning.plan_worlds
    assert sim.WorldPlan is planning.WorldPlan and sim.SUBJECTS is human.SUBJECTS


def test_sim_modules_say_what_they_are_and_import_the_project_at_the_top():
    """Every module of ``sim`` opens with a docstring, and none imports the project inside a
    function (the package's lazy names go through ``importlib`` in its ``__init__``)."""
    folder = pathlib.Path(sim.__file__).parent
    for path in sorted(folder.glob("*.py")):
        tree = ast.parse(path.read_text())
        assert ast.get_docstring(tree), path.name
        functions = [n for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))]
        for fn in functions:
            for node in ast.walk(fn):
                if isinstance(node, ast.ImportFrom):
                    project = node.level > 0 or (node.module or "").split(".")[0] == "danceestim"
                elif isinstance(node, ast.Import):
                    project = any(a.name.split(".")[0] == "danceestim" for a in node.names)
                else:
                    continue
                assert not project, f"{path.name}: {fn.name} imports the project (line {node.lineno})"
