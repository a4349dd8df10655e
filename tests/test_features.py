"""Feature Extractor: T equal *time* segments, partial samples weighted (paper Fig. 4, O_t).

References are written naively here: the integral of the piecewise-constant signal (sample
``i`` holds on ``[i, i + 1)``) over each segment, one window and one sample at a time.
"""

import numpy as np
import pytest
from test_estimator import synthetic_dataset

from danceestim import online
from danceestim.estimator import EstimatorConfig
from danceestim.features import (
    extract_instant,
    extract_windows,
    segment_edges,
    segment_weights,
    window_samples,
    windows_for,
)

R, S, D = 3, 240, 6


@pytest.fixture
def forces(rng):
    # a mean far from 0 makes the cumulative sums large: the differences must still be exact enough
    return (rng.normal(size=(R, S, D)) + 5.0 * rng.normal(size=(1, 1, D))).astype(np.float32)


def _naive(x, end, t_effective, n_segments, rate):
    """``[T, D]`` segment means of the window of ``t_effective * rate`` samples ending at
    sample time ``end``, by integrating the piecewise-constant signal sample by sample."""
    length = t_effective * rate
    out = np.zeros((n_segments, x.shape[1]))
    for k in range(n_segments):
        a = end - length + k * length / n_segments
        b = end - length + (k + 1) * length / n_segments
        total = np.zeros(x.shape[1])
        for i in range(int(np.floor(a)), int(np.ceil(b))):
            total += x[i].astype(np.float64) * max(0.0, min(i + 1.0, b) - max(float(i), a))
        out[k] = total / (b - a)
    return out


def _blocks_by_cumsum(x, rollout, end, width, n_segments):
    """The plain block means of whole-sample segments (the Feature Extractor before equal-time
    weighting): float64 cumulative sums, differenced, divided by the block size, as float32."""
    cs = np.concatenate([np.zeros((x.shape[0], 1, x.shape[2])), np.cumsum(x, 1, dtype=np.float64)], 1)
    edges = np.arange(n_segments + 1) * (width // n_segments)
    c = cs[rollout[:, None], (end - width)[:, None] + edges[None]]
    return ((c[:, 1:] - c[:, :-1]) / np.diff(edges)[None, :, None]).astype(np.float32)


GEOMETRIES = [  # (t_effective, n_segments, rate): whole and fractional segments and windows
    (0.3, 8, 100.0),  # 30 samples, 3.75 a segment (was 4/4/3/4/4/3/4/4)
    (0.37, 7, 100.0),  # 37 samples, 5.29 a segment
    (0.305, 8, 100.0),  # 30.5 samples: the window's start is inside a sample too
    (0.25, 3, 47.0),  # 11.75 samples at an odd rate
    (0.3, 8, 30.0),  # 9 samples for 8 segments: every segment shorter than two samples
    (0.075, 8, 100.0 + 2 / 3),  # 7.55 samples for 8 segments: too short, see below
]


@pytest.mark.parametrize("geom", GEOMETRIES[:-1])
@pytest.mark.parametrize("offset", [0.0, -0.05, 0.033, -0.123])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_equal_time_segments_against_the_integral(forces, geom, offset, dtype):
    t_effective, n_segments, rate = geom
    x = forces.astype(dtype)
    rollout = np.array([0, 2, 1, 2, 0])
    boundary = np.array([120, 200, 57, 160, 90])
    got = extract_windows(x, np.full(R, S), rollout, boundary, t_effective=t_effective, n_segments=n_segments,
                          rate_hz=rate, offset=offset)
    assert got.shape == (len(rollout), n_segments, D) and got.dtype == np.float32
    for b, (r, e) in enumerate(zip(rollout, boundary)):
        end = e + int(round(offset * rate))  # the window's end stays on the sample grid
        want = _naive(x[r], end, t_effective, n_segments, rate)
        # float32 output: a few float32 ulps of the values (about 5 here)
        np.testing.assert_allclose(got[b], want, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("geom", [(0.3, 3, 100.0), (0.3, 10, 100.0), (0.6, 6, 100.0), (0.3, 1, 100.0),
                                  (0.08, 8, 100.0), (0.24, 4, 50.0), (0.7, 7, 10.0)])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_whole_segments_are_the_plain_block_means_bit_for_bit(forces, geom, dtype):
    t_effective, n_segments, rate = geom
    x = forces.astype(dtype)
    width = int(round(t_effective * rate))
    assert width % n_segments == 0  # the premise: t_effective * rate a multiple of T (0.3 * 100 != 30 in floats)
    assert window_samples(t_effective, rate) == width
    rollout, boundary = np.array([0, 2, 1, 1]), np.array([120, S, 80, width])  # S: the window's end is the data's
    got = extract_windows(x, np.full(R, S), rollout, boundary, t_effective=t_effective, n_segments=n_segments,
                          rate_hz=rate)
    np.testing.assert_array_equal(got, _blocks_by_cumsum(x, rollout, boundary, width, n_segments))
    n = width // n_segments
    for b, (r, e) in enumerate(zip(rollout, boundary)):
        blocks = x[r, e - width: e].astype(np.float64).reshape(n_segments, n, D).mean(1)
        np.testing.assert_allclose(got[b], blocks, rtol=1e-6, atol=1e-6)  # float32 rounding of the means
    np.testing.assert_array_equal(segment_edges(t_effective, n_segments, rate), np.arange(n_segments + 1) * n)


def test_equal_time_weights_of_the_4_4_3_case():
    """T_eff = 0.3 s, T = 8 at 100 Hz: 30 samples, every segment 3.75 of them (rounded whole
    samples gave 4/4/3/4/4/3/4/4)."""
    edges = segment_edges(0.3, 8, 100.0)
    assert edges.dtype == np.float64 and edges[-1] == 30.0  # 0.3 * 100 = 30.000000000000004 taken as 30
    np.testing.assert_allclose(np.diff(edges), 3.75, rtol=0, atol=1e-12)
    w = segment_weights(edges)
    assert w.shape == (8, 30)
    seg = w * np.diff(edges)[:, None]  # the part of each sample period inside each segment
    np.testing.assert_allclose(seg.sum(1), 0.3 * 100.0 / 8, rtol=1e-12)  # each segment: T_eff * rate / T samples
    np.testing.assert_allclose(seg.sum(0), 1.0, rtol=1e-12)  # each sample period shared out exactly once
    np.testing.assert_allclose(w.sum(1), 1.0, rtol=1e-12)
    # sample 3 is cut by the first edge (3.75): 3/4 in segment 0, 1/4 in segment 1
    np.testing.assert_allclose(seg[:2, 3], [0.75, 0.25], rtol=1e-12)
    assert np.count_nonzero(seg[0]) == 4 and np.count_nonzero(seg[1]) == 5  # samples 0..3 and 3..7


@pytest.mark.parametrize("geom", GEOMETRIES[:-1] + [(0.3, 3, 100.0)])
def test_weights_are_the_windows_means_of_an_impulse(geom):
    """extract_windows and segment_weights (the online matmul) are the same linear map: on a
    unit impulse at window sample j, the means are column j of the weights."""
    t_effective, n_segments, rate = geom
    w = segment_weights(segment_edges(t_effective, n_segments, rate))
    width = w.shape[1]
    assert width == int(np.ceil(t_effective * rate - 1e-9))
    end = width + 5
    x = np.zeros((1, end, width))
    x[0, end - width + np.arange(width), np.arange(width)] = 1.0
    got = extract_windows(x, np.array([end]), np.array([0]), np.array([end]), t_effective=t_effective,
                          n_segments=n_segments, rate_hz=rate)[0]
    np.testing.assert_allclose(got, w, rtol=1e-6, atol=1e-7)  # float32 output of float64 weights
    naive = np.stack([_naive(x[0], end, t_effective, n_segments, rate)[:, j] for j in range(width)], 1)
    np.testing.assert_allclose(w, naive, rtol=1e-12, atol=1e-12)


def test_a_constant_signal_gives_the_constant(rng):
    value = rng.normal(size=D) * 10
    x = np.broadcast_to(value, (1, 100, D)).astype(np.float64)
    for t_effective, n_segments, rate in GEOMETRIES[:-1]:
        got = extract_windows(x, np.array([100]), np.array([0, 0]), np.array([60, 100]), t_effective=t_effective,
                              n_segments=n_segments, rate_hz=rate)
        np.testing.assert_allclose(got, np.broadcast_to(value, got.shape).astype(np.float32), rtol=1e-6)


def test_window_fit_with_a_fractional_start(forces):
    """30.5 samples touch 31: a window ending at 31 fits (its start 0.5 is inside sample 0),
    one ending at 30 would need half of sample -1."""
    geom = dict(t_effective=0.305, n_segments=8, rate_hz=100.0)
    assert window_samples(0.305, 100.0) == 30.5
    extract_windows(forces, np.full(R, S), np.array([0]), np.array([31]), **geom)
    with pytest.raises(ValueError, match=r"window 0 \(dance 0, samples -0.5..30\) does not fit"):
        extract_windows(forces, np.full(R, S), np.array([0]), np.array([30]), **geom)
    with pytest.raises(ValueError, match="does not fit"):
        extract_windows(forces, np.full(R, S), np.array([0]), np.array([S - 1]), offset=0.02, **geom)


def test_too_short_a_window_names_the_numbers(forces):
    """The rule: t_effective * rate >= T (every segment at least one sample period); fractional
    windows below it are an error even where rounding would have reached T."""
    t_effective, n_segments, rate = GEOMETRIES[-1]
    assert round(t_effective * rate) >= n_segments > t_effective * rate  # the old rounding let it through
    for call in (lambda: segment_edges(t_effective, n_segments, rate),
                 lambda: extract_windows(forces, np.full(R, S), np.array([0]), np.array([100]),
                                         t_effective=t_effective, n_segments=n_segments, rate_hz=rate)):
        with pytest.raises(ValueError, match=r"window too short: t_effective=0.075 s .* gives 7.55 samples, "
                                             r"fewer than n_segments=8"):
            call()
    assert len(segment_edges(0.08, 8, 100.0)) == 9  # exactly T samples is enough


def test_instant_and_windows_for_weight_partial_samples(rng):
    ds = synthetic_dataset(rng, n_trials=1)
    assert ds.rate_hz == 100.0
    table = ds.transitions()
    forces = ds.forces
    got = extract_instant(ds, table, t_instant=0.015)  # 1.5 samples: half of e-2, all of e-1
    for b, (r, e) in enumerate(zip(table.rollout, table.boundary)):
        want = (0.5 * forces[r, e - 2].astype(np.float64) + forces[r, e - 1]) / 1.5
        np.testing.assert_allclose(got[b], want, rtol=1e-6, atol=1e-6)
    w = windows_for(ds, table, t_effective=0.37, n_segments=7, offset=-0.05)
    for b, (r, e) in enumerate(zip(table.rollout, table.boundary)):
        np.testing.assert_allclose(w[b], _naive(forces[r], e - 5, 0.37, 7, 100.0), rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="t_instant=0.008 s at 100.0 Hz is shorter than one sample"):
        extract_instant(ds, table, t_instant=0.008)  # 0.8 samples (rounding made it one before)


@pytest.mark.parametrize("geom", [(0.3, 8, 100.0), (0.305, 8, 100.0), (0.37, 7, 100.0), (0.3, 3, 100.0)])
@pytest.mark.parametrize("offset", [0.0, -0.05])
def test_online_stream_equals_offline_windows(forces, geom, offset):
    """The streaming Feature Extractor (ring buffer, weights matrix) gives the offline means."""
    t_effective, n_segments, rate = geom
    cfg = EstimatorConfig(n_segments=n_segments, t_effective=t_effective, offset=offset)
    spec = online.online_spec(cfg, rate)
    assert spec.window == int(np.ceil(t_effective * rate - 1e-9)) and spec.lag == -int(round(offset * rate))
    np.testing.assert_array_equal(spec.edges, segment_edges(t_effective, n_segments, rate))
    boundary = 150
    want = extract_windows(forces, np.full(R, S), np.array([1]), np.array([boundary]), t_effective=t_effective,
                           n_segments=n_segments, rate_hz=rate, offset=offset)[0]
    stream = online.init_stream(spec, D)
    for x in forces[1, boundary - spec.length - 7: boundary]:  # 7 extra: the ring buffer wraps
        stream = online.push(spec, stream, x)
    assert bool(online.ready(spec, stream))
    got = np.asarray(online.stream_window(spec, stream))
    # float32 matmul on the device vs float64 cumulative sums: float32 rounding of a sum of W terms
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_online_weights_of_whole_segments_are_unchanged():
    """Whole-sample segments: the online weights are exactly 1 / n on each block (as before)."""
    spec = online.online_spec(EstimatorConfig(n_segments=6, t_effective=0.6), 100.0)
    assert spec.window == 60 and spec.edges == tuple(float(e) for e in range(0, 61, 10))
    w = online._segment_weights(spec)
    member = (np.arange(60)[None] // 10) == np.arange(6)[:, None]
    np.testing.assert_array_equal(w, member / 10.0)


@pytest.mark.parametrize("geom", [(0.075, 8, 100.0 + 2 / 3), (0.08, 8, 100.0), (0.3, 8, 100.0), (0.3, 10, 30.0),
                                  (0.3, 9, 30.0), (0.29, 9, 30.0)])
def test_config_check_is_the_extractors_rule(geom):
    """experiments' config check refuses exactly the windows the Feature Extractor refuses."""
    from danceestim.experiments.configs import _check_window

    t_effective, n_segments, rate = geom
    try:
        segment_edges(t_effective, n_segments, rate)
        short = False
    except ValueError as e:
        assert "window too short" in str(e)
        short = True
    assert short == (t_effective * rate < n_segments - 1e-9)
    if short:
        with pytest.raises(ValueError, match="every segment needs a sample period"):
            _check_window("hmm.t_effective", t_effective, 0.0, "hmm.n_segments", n_segments, rate)
    else:
        _check_window("hmm.t_effective", t_effective, 0.0, "hmm.n_segments", n_segments, rate)


@pytest.mark.parametrize("edges", [[0.0], [1.0, 2.0], [0.0, 2.0, 2.0], [0.0, np.nan], [[0.0, 1.0]]])
def test_segment_weights_refuses_bad_edges(edges, user_errors):
    with pytest.raises(ValueError, match="edges must be"):
        segment_weights(np.asarray(edges))
