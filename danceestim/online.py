"""Online CAST: the Step Estimator as a streaming component of the robot's control loop.

The robot pushes one F/T sample a control period and asks for a decision at each step
boundary. The pure core (traceable: usable inside a ``lax.scan``, vmappable over worlds):

* :class:`OnlineSpec` (static geometry: rate, the Feature Extractor's segment edges, lag) from
  :func:`online_spec`;
* :class:`Stream` (a pytree: a ring buffer of the last ``t_effective`` seconds, plus the lag
  of a negative ``offset``) from :func:`init_stream`; :func:`push` writes one sample, O(D);
* :func:`stream_window` the Feature Extractor on the buffer (``[T, D]`` segment means);
* :class:`OnlineCore` a fitted method's decision as a pytree (``StepEstimator.online_core``,
  ``NeuralNetwork.online_core``) and :func:`core_decide`: for the HMM, the Calculator over only
  the previous step's ``K <= 3`` candidate models and the Evaluator, with ``kappa`` and ``L``
  as data, so one compiled program serves any of them.

Host side: ``StepEstimator.online(rate_hz)`` (or ``NeuralNetwork.online``) gives an
:class:`OnlineEstimator` (``push``, ``decide``, ``reset``) backed by an ahead-of-time compiled
executable; :func:`export_decider` writes the fitted decision function with ``jax.export`` to
one file that :func:`load_decider` (needing only ``jax`` and ``numpy``) turns back into a
callable.

The ring buffer is written sample by sample and the segment means are summed from it at
decision time (a decision is rare: once a step), so no running sum drifts over a long dance.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import logsumexp

from danceestim.data import load_npz, save_npz
from danceestim.errors import FormatError
from danceestim.evaluator import check_kappa, check_l
from danceestim.evaluator import decide as evaluator_decide
from danceestim.features import segment_edges, segment_weights
from danceestim.files import json_digest
from danceestim.hmm import check_obs_values, filtering
from danceestim.hmm._stats import lse_leading
from danceestim.hmm.emissions import component_log_probs, prepare
from danceestim.knowledge import STOP, Step, candidate_table
from danceestim.validation import as_array, check_int, check_real

__all__ = [
    "OnlineSpec",
    "Stream",
    "online_spec",
    "init_stream",
    "push",
    "stream_window",
    "ready",
    "OnlineCore",
    "hmm_core",
    "core_scores",
    "core_decide",
    "prepare_models",
    "OnlineEstimator",
    "LoadedDecider",
    "export_decider",
    "load_decider",
    "EXPORT_FORMAT",
]

EXPORT_FORMAT = 2
"""The decider file's format version (its header's ``version``; the header's ``kind`` is ``"decider"``)."""


@dataclasses.dataclass(frozen=True)
class OnlineSpec:
    """Static geometry of the streaming Feature Extractor (hashable: a ``jit`` static arg).

    Attributes:
        rate_hz: the stream's sample rate.
        edges: ``T + 1`` segment edges in samples from the window start, floats (as
            ``features.segment_edges``: fractional where ``t_effective * rate`` is not a
            multiple of T, the last one the window length ``L``, possibly fractional too).
        lag: samples between the window's end and the newest sample (``-offset * rate``).
    """

    rate_hz: float
    edges: tuple[float, ...]
    lag: int = 0

    @property
    def window(self) -> int:
        """``W = ceil(L)``: the samples the window's segment weights touch."""
        return int(np.ceil(self.edges[-1]))

    @property
    def length(self) -> int:
        """Ring buffer length: the window plus the lag."""
        return self.window + self.lag

    @property
    def n_segments(self) -> int:
        return len(self.edges) - 1


def online_spec(config, rate_hz: float) -> OnlineSpec:
    """The :class:`OnlineSpec` of an :class:`~danceestim.EstimatorConfig` at ``rate_hz``.

    The same segment edges as the offline Feature Extractor; a window that ends before the
    boundary (``offset < 0``) becomes a lag. A window ending after it cannot be streamed.
    """
    rate_hz = check_real("rate_hz", rate_hz, lo=0.0, lo_open=True)
    edges = segment_edges(config.t_effective, config.n_segments, rate_hz)
    shift = int(round(config.offset * rate_hz))
    if shift > 0:
        raise ValueError(
            f"offset={config.offset} s puts the window's end {shift} samples after the boundary: "
            "an online estimator cannot look ahead (use offset <= 0)"
        )
    return OnlineSpec(float(rate_hz), tuple(float(e) for e in edges), -shift)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Stream:
    """The streaming buffer (a pytree). ``buf [length, D]`` ring, ``head`` the slot of the
    next write, ``count`` the samples pushed so far (saturates at 2**30)."""

    buf: Any
    head: Any
    count: Any


def init_stream(spec: OnlineSpec, n_features: int = 6, dtype=jnp.float32) -> Stream:
    """An empty stream (traceable)."""
    return Stream(jnp.zeros((spec.length, n_features), dtype), jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))


def push(spec: OnlineSpec, stream: Stream, sample) -> Stream:
    """Append one sample ``[D]``: one row written, O(D). Pure."""
    buf = jax.lax.dynamic_update_index_in_dim(stream.buf, jnp.asarray(sample, stream.buf.dtype), stream.head, 0)
    head = jnp.where(stream.head + 1 >= spec.length, 0, stream.head + 1).astype(jnp.int32)
    return Stream(buf, head, jnp.minimum(stream.count + 1, 2**30).astype(jnp.int32))


def ready(spec: OnlineSpec, stream: Stream):
    """Whether enough samples were pushed for a full window (traceable bool)."""
    return stream.count >= spec.length


def stream_window(spec: OnlineSpec, stream: Stream):
    """The Feature Extractor on the stream: ``[T, D]`` means of the window's segments (the
    window ends ``lag`` samples before the newest one). Pure; meaningful once :func:`ready`."""
    order = (stream.head + jnp.arange(spec.length)) % spec.length  # oldest first
    chrono = stream.buf[order][: spec.window]  # [W, D]
    return jnp.asarray(_segment_weights(spec), chrono.dtype) @ chrono


def _candidate_tails(prep, prev, window, n_last):
    """``log P_k`` (eq. 13, L = ``n_last``) of ``prev``'s candidates under the 12 models'
    precomputed scoring quantities ``prep`` (batch ``[12]``): ``[K_max]``, ``-inf`` padding.
    Only the ``K <= 3`` candidates are scored; the per-model work (inverse Cholesky factors)
    was done once by :func:`prepare_models`."""
    model_idx, _, valid = candidate_table()
    cand = jax.tree.map(lambda x: x[jnp.asarray(model_idx)[prev]], prep)
    lp = jax.vmap(lambda p: _tail_at(p, window, n_last))(cand)  # [K]
    return jnp.where(jnp.asarray(valid)[prev], lp, -jnp.inf)


def _tail_at(prep, window, n_last):
    """Eq. 13 for one prepared model and L = ``n_last`` (data): ``log P(O) + log sum`` of the
    last L final-state posteriors = ``logsumexp`` of the last L final forward variables."""
    log_b = lse_leading(component_log_probs(prep, window.astype(prep.center.dtype)))  # [T, N]
    # unrolled over the handful of frames: one fused program, no loop to dispatch per frame
    final = filtering.banded_forward(prep.log_init, filtering.band_into(prep.band), log_b, unroll=True)
    n = final.shape[0]
    last = jnp.arange(n) >= n - n_last
    return logsumexp(jnp.where(last, final, -jnp.inf))


def prepare_models(params):
    """The per-model scoring quantities of a subject's 12 models, computed once."""
    return jax.vmap(prepare)(params)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class OnlineCore:
    """A fitted method's online decision, as a pytree (what a simulated robot carries into its
    ``lax.scan``; vmappable over worlds). Made by ``StepEstimator.online_core`` (:func:`hmm_core`)
    and ``NeuralNetwork.online_core`` (``baselines.nn_core``); decided by :func:`core_decide`.

    Attributes:
        models: the method's fitted quantities (``hmm``: the 12 models' precomputed scoring
            quantities, batch ``[12]`` or ``[S, 12]``; ``nn``: the fitted ``NNState``).
        subjects: ``[S]`` sorted subject ids of a per-subject estimator, else ``None``.
        log_kappa: the Evaluator's threshold (data; its dtype is the core's working dtype).
        n_last: ``L`` (data; unused by ``nn``).
        spec: the stream geometry (static): T_effective windows for ``hmm``, the
            ``t_instant`` mean for ``nn``.
        kind: the method's name, ``"hmm"`` or ``"nn"`` (static; a label, not a switch).
        score: ``score(models, subjects, window [T, D], prev, subject, n_last) -> [K_max]``,
            the method's own scores of ``prev``'s candidates (static: a module-level function).
        n_states: the range of L (static; N of the HMMs, 1 for the NN).
    """

    models: Any
    subjects: Any
    log_kappa: Any
    n_last: Any
    spec: OnlineSpec = dataclasses.field(metadata=dict(static=True))
    kind: str = dataclasses.field(metadata=dict(static=True))
    score: Callable = dataclasses.field(metadata=dict(static=True))
    n_states: int = dataclasses.field(metadata=dict(static=True))

    @property
    def dtype(self):
        """The working float type of the stream and the scores."""
        return jnp.asarray(self.log_kappa).dtype

    @property
    def kappa(self) -> float:
        return float(np.exp(np.asarray(self.log_kappa, np.float64)))

    def init_stream(self, n_features: int = 6) -> Stream:
        """An empty stream of this core's geometry."""
        return init_stream(self.spec, n_features, self.dtype)


def _hmm_scores(prep, subjects, window, prev, subject, n_last):
    """eq. 13 of ``prev``'s candidates under the (subject's) 12 prepared models."""
    if subjects is not None:
        pos = jnp.searchsorted(subjects, jnp.asarray(subject))
        prep = jax.tree.map(lambda x: x[pos], prep)
    return _candidate_tails(prep, prev, window, n_last)


def hmm_core(params, subjects, spec: OnlineSpec, *, kappa: float, n_last: int) -> OnlineCore:
    """The :class:`OnlineCore` of HMM models ``[12]`` (``subjects=None``) or ``[S, 12]``."""
    batch = params.batch_shape
    flat = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[len(batch):]), params)
    prep = jax.tree.map(lambda x: x.reshape(batch + x.shape[1:]), prepare_models(flat))
    dtype = params.dtype
    return OnlineCore(prep, None if subjects is None else jnp.asarray(subjects, jnp.int32),
                      jnp.asarray(np.log(float(check_kappa(kappa))), dtype),
                      jnp.asarray(int(check_l(n_last, params.n_states)), jnp.int32), spec, "hmm", _hmm_scores,
                      int(params.n_states))


def core_scores(core: OnlineCore, stream: Stream, prev, subject=None, *, n_last=None):
    """Per candidate of ``prev`` (``[K_max]``, ``-inf`` on padding columns) the score the
    Evaluator thresholds: eq. 13 (``log P_k``) for the HMM, the log-probability for the NN.
    Pure, traceable; what :func:`core_decide` decides on (and a closed loop's second guess)."""
    window = stream_window(core.spec, stream)
    return core.score(core.models, core.subjects, window, prev, subject, core.n_last if n_last is None else n_last)


def core_decide(core: OnlineCore, stream: Stream, prev, subject=None, *, log_kappa=None, n_last=None):
    """The method's decision from the stream: a Step value or -1 (STOP). Pure, traceable;
    ``log_kappa`` / ``n_last`` override the core's (data)."""
    lk = core.log_kappa if log_kappa is None else log_kappa
    return evaluator_decide(core_scores(core, stream, prev, subject, n_last=n_last), prev, lk)


def _buffer_decider(core: OnlineCore, subject, n_features: int):
    """``(decide(prev, buffer [W + lag, D] oldest first, log_kappa, n_last), argument specs)``:
    the one decision program the host wrapper compiles and :func:`export_decider` exports."""
    spec = core.spec

    def fn(prev, chrono, log_kappa, n_last):
        stream = Stream(chrono, jnp.zeros((), jnp.int32), jnp.asarray(spec.length, jnp.int32))
        return core_decide(core, stream, prev, subject, log_kappa=log_kappa, n_last=n_last)

    args = (jax.ShapeDtypeStruct((), jnp.int32), jax.ShapeDtypeStruct((spec.length, n_features), core.dtype),
            jax.ShapeDtypeStruct((), core.dtype), jax.ShapeDtypeStruct((), jnp.int32))
    return jax.jit(fn), args


class OnlineEstimator:
    """A fitted method as a streaming component: ``push`` samples, ``decide`` at a boundary.

    Made by ``StepEstimator.online(rate_hz)`` or ``NeuralNetwork.online(rate_hz)`` from an
    :class:`OnlineCore`. The ring buffer lives on the host (``push`` is one row copy);
    ``decide`` orders the buffer and runs one ahead-of-time compiled executable (Feature
    Extractor, the candidates' forward passes, the Evaluator; kappa and L are arguments).
    Checks per call are O(1) in the history: shape, dtype and finiteness of what is pushed.
    """

    def __init__(self, core: OnlineCore, *, subject: int | None = None, n_features: int = 6):
        self.core = core
        self.spec = core.spec
        self.name = core.kind
        self.subject = subject
        self.kappa = core.kappa
        self.n_last = int(core.n_last)
        self._d = n_features
        self._dtype = np.dtype(core.dtype)
        fn, args = _buffer_decider(core, subject, n_features)
        self._decide = fn.lower(*args).compile()
        self.reset()

    def reset(self) -> None:
        """Forget every pushed sample (a new dance)."""
        self._buf = np.zeros((self.spec.length, self._d), self._dtype)
        self._head = 0
        self.count = 0

    def push(self, samples) -> None:
        """Append ``[D]`` or ``[n, D]`` samples (float, finite), oldest first."""
        x = np.asarray(samples)
        if x.dtype.kind != "f":
            raise TypeError(f"samples must be float32 or float64, got dtype {x.dtype}")
        if x.ndim == 1:
            x = x[None]
        if x.ndim != 2 or x.shape[1] != self._d:
            raise ValueError(f"samples must have shape [{self._d}] or [n, {self._d}], got {np.shape(samples)}")
        check_obs_values(x, None, self._dtype, what="samples")  # finite, and within what the dtype scores
        n = len(x)
        length = self.spec.length
        if n >= length:
            self._buf[:] = x[-length:]
            self._head = 0
        else:
            first = min(n, length - self._head)
            self._buf[self._head: self._head + first] = x[:first]
            self._buf[: n - first] = x[first:]
            self._head = (self._head + n) % length
        self.count += n

    def window(self) -> np.ndarray:
        """The current window's samples ``[W, D]``, oldest first (without the lag)."""
        return self._chrono()[: self.spec.window]

    def _chrono(self) -> np.ndarray:
        """The whole buffer ``[W + lag, D]``, oldest first; an error before it is full."""
        if self.count < self.spec.length:
            raise ValueError(
                f"too short a stream: {self.count} samples pushed, a decision needs {self.spec.length} "
                f"({self.spec.window} for t_effective at {self.spec.rate_hz:g} Hz"
                + (f" plus a lag of {self.spec.lag})" if self.spec.lag else ")")
            )
        return np.concatenate([self._buf[self._head:], self._buf[: self._head]])

    def decide(self, prev, *, kappa: float | None = None, n_last: int | None = None) -> int:
        """The next step after ``prev`` (a Step value, name or int): a Step value, or -1 (STOP)."""
        prev = _check_prev(prev)
        kap = self.kappa if kappa is None else float(check_kappa(kappa))
        nl = self.n_last if n_last is None else int(check_l(n_last, self.core.n_states))
        return int(self._decide(np.int32(prev), self._chrono(), self._dtype.type(np.log(kap)), np.int32(nl)))

    def export(self, path) -> None:
        """Write the fitted decision function to ``path`` (see :func:`export_decider`)."""
        export_decider(self.core, path, subject=self.subject, n_features=self._d)


def _segment_weights(spec: OnlineSpec) -> np.ndarray:
    """``[T, W]``: the Feature Extractor's equal-time segment means as one matmul on the
    window's samples (``features.segment_weights``: a sample cut by a segment edge counts with
    the part of its period in each segment; ``1 / n_k`` where the edges are whole samples)."""
    return segment_weights(np.asarray(spec.edges, np.float64))


def _check_prev(prev) -> int:
    """A previous step (a Step, its name or its int value) as an int, or a ``ValueError``."""
    if isinstance(prev, str):
        prev = Step.parse(prev)
    if isinstance(prev, (bool, np.bool_)) or not isinstance(prev, (int, np.integer)) or not 0 <= int(prev) < len(Step):
        raise ValueError(f"unknown previous step {prev!r} (Step values are 0..{len(Step) - 1}: "
                         f"{', '.join(s.name for s in Step)})")
    return int(prev)


def _decider_digest(header: dict, program: bytes) -> str:
    """SHA-256 over the header (canonical JSON with ``json.dumps``' default separators, without its
    own ``sha256``) and the program (``files.json_digest``)."""
    return json_digest({k: v for k, v in header.items() if k != "sha256"}, program, compact=False)


def export_decider(core: OnlineCore, path, *, subject: int | None = None, n_features: int = 6) -> None:
    """Serialise ``decide(prev, buffer [W + lag, D], log_kappa, n_last) -> step`` with the
    fitted models baked in (``jax.export``), plus a JSON header, into one ``.npz`` file that
    :func:`load_decider` reads with ``jax`` and ``numpy`` only.

    The header carries a SHA-256 digest of itself and the program, so a changed byte is
    refused on load."""
    spec = core.spec
    fn, args = _buffer_decider(core, subject, n_features)
    exp = jax.export.export(fn)(*args)
    program = bytes(exp.serialize())
    header = dict(version=EXPORT_FORMAT, kind="decider", method=core.kind, rate_hz=spec.rate_hz,
                  edges=list(spec.edges), lag=spec.lag, length=spec.length, n_features=n_features,
                  dtype=np.dtype(core.dtype).name, kappa=core.kappa, n_last=int(core.n_last),
                  n_states=core.n_states, subject=subject, steps=[s_.name for s_ in Step], stop=int(STOP))
    header["sha256"] = _decider_digest(header, program)
    save_npz(path, header, {"exported": np.frombuffer(program, np.uint8)}, kind="decider")


class LoadedDecider:
    """A decision function read by :func:`load_decider`: ``decider(prev, samples)`` with
    ``samples [length, D]`` the last ``header['length']`` F/T samples, oldest first (the
    window plus the lag of a negative offset)."""

    def __init__(self, header: dict, exported):
        self.header = header
        self._exp = exported
        self._dtype = np.dtype(header["dtype"])

    def __call__(self, prev: int, samples, *, kappa: float | None = None, n_last: int | None = None) -> int:
        h = self.header
        prev = _check_prev(prev)
        w = as_array("samples", samples)
        if w.dtype.kind not in "fiu" or w.dtype.kind == "b":
            raise TypeError(f"samples must be real numbers, got dtype {w.dtype}")
        if w.shape != (h["length"], h["n_features"]):
            raise ValueError(f"samples must have shape [{h['length']}, {h['n_features']}], got {w.shape}")
        check_obs_values(w, None, self._dtype, what="samples")
        w = w.astype(self._dtype)
        kap = h["kappa"] if kappa is None else float(check_kappa(kappa))
        nl = h["n_last"] if n_last is None else int(check_l(n_last, h["n_states"]))
        return int(self._exp.call(np.int32(prev), w, self._dtype.type(np.log(kap)), np.int32(nl)))


def _check_decider_header(h: dict) -> None:
    """Every header field of the right type and range, and consistent with the others."""
    if h["method"] not in ("hmm", "nn"):
        raise ValueError(f"method must be 'hmm' or 'nn', got {h['method']!r}")
    check_real("rate_hz", h["rate_hz"], lo=0.0, lo_open=True)
    edges = h["edges"]
    if not isinstance(edges, list) or len(edges) < 2:
        raise ValueError("edges must be a list of at least two segment edges")
    e = np.asarray([check_real("edges[i]", x, lo=0.0) for x in edges])
    if e[0] != 0.0 or np.any(np.diff(e) <= 0):
        raise ValueError("edges must start at 0 and increase")
    lag = check_int("lag", h["lag"], lo=0)
    check_int("length", h["length"], lo=1)
    if h["length"] != int(np.ceil(e[-1])) + lag:
        raise ValueError(f"length {h['length']} is not the window ({int(np.ceil(e[-1]))}) plus the lag ({lag})")
    check_int("n_features", h["n_features"], lo=1)
    if h["dtype"] not in ("float32", "float64"):
        raise ValueError(f"dtype must be float32 or float64, got {h['dtype']!r}")
    n_states = check_int("n_states", h["n_states"], lo=1)
    check_real("kappa", h["kappa"], lo=1.0)
    check_l(check_int("n_last", h["n_last"]), n_states)
    if h["method"] == "nn" and (n_states != 1 or len(edges) != 2):
        raise ValueError("an nn decider has one input segment and n_states 1")
    if h["subject"] is not None:
        check_int("subject", h["subject"], lo=0)
    if h["steps"] != [s.name for s in Step] or h["stop"] != int(STOP):
        raise ValueError(f"the step names {h['steps']} / STOP {h['stop']} are not this version's "
                         f"({[s.name for s in Step]} / {int(STOP)})")


def load_decider(path) -> LoadedDecider:
    """Read a file written by :func:`export_decider` (only ``jax`` and ``numpy`` are needed).

    The file is exactly what was exported or it is refused: a damaged, foreign or edited file
    (its digest does not match, a header field is missing or out of range, the program's
    signature is not the header's) is one :class:`~danceestim.errors.FormatError` naming it;
    no file at ``path`` is a :class:`~danceestim.errors.MissingFileError`."""
    header, z = load_npz(path, EXPORT_FORMAT, "decider", required=("exported",))
    blob = z["exported"]
    if blob.dtype != np.uint8 or blob.ndim != 1:
        raise FormatError(f"{path}: the decider's program must be a 1-d uint8 array, got {blob.dtype} {blob.shape}")
    program = blob.tobytes()
    digest = header["sha256"]
    if not isinstance(digest, str) or digest != _decider_digest(dict(header), program):
        raise FormatError(f"{path}: the decider's header and program do not match the digest written with them "
                          "(the file was changed or damaged after export); export it again")
    try:
        _check_decider_header(header)
    except (TypeError, ValueError) as exc:
        raise FormatError(f"{path}: not a valid decider header: {exc}") from None
    try:
        exported = jax.export.deserialize(bytearray(program))
    except Exception as exc:  # noqa: BLE001 -- flatbuffers/StableHLO errors of a program that cannot be read
        raise FormatError(f"{path}: the decider's program cannot be read ({type(exc).__name__}: {exc})") from None
    dt = np.dtype(header["dtype"])
    want = [((), np.dtype(np.int32)), ((header["length"], header["n_features"]), dt), ((), dt),
            ((), np.dtype(np.int32))]
    got = [(tuple(a.shape), np.dtype(a.dtype)) for a in exported.in_avals]
    out = [(tuple(a.shape), np.dtype(a.dtype)) for a in exported.out_avals]
    if got != want or len(out) != 1 or out[0][0] != () or out[0][1].kind not in "iu":
        raise FormatError(f"{path}: the decider's program takes {got} and returns {out}, not the header's "
                          f"{want} -> one step")
    return LoadedDecider(dict(header), exported)


def __getattr__(name):
    # ``online.nn_core`` lives in ``danceestim.baselines`` (the NN's own module); the old name
    # resolves there for one more version.
    if name == "nn_core":
        import danceestim.baselines

        return danceestim.baselines.nn_core
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
