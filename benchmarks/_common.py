"""Helpers shared by the benchmark scripts (run as ``python benchmarks/<name>.py``)."""

from __future__ import annotations

import collections
import glob
import json
import os
import pathlib
import re
import tempfile
import time

import numpy as np

_HERE = os.path.dirname(os.path.abspath(__file__))


def median_seconds(fn, repeats: int) -> float:
    """Median wall time of ``fn()`` over ``repeats`` calls, waiting for JAX results."""
    import jax

    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def write_json(path, payload: dict) -> None:
    out = pathlib.Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(payload, indent=2))
    print(f"wrote {out}")


def thunk_shares(compiled, run, label) -> dict[str, float]:
    """Share of the XLA thunk time of one traced ``run()`` (a call of ``compiled``, warmed
    up) per ``label(op_name)`` of each leaf thunk (no while/conditional/call: no double
    counting). Tracing adds a cost per thunk: read the shares, not the times."""
    import jax

    labels = {}
    for line in compiled.as_text().splitlines():
        hit = re.match(r'\s*(?:ROOT )?%?([\w.\-]+) = (?:\([^)]*\)|\S+) ([\w\-]+)\(.*?op_name="([^"]+)"', line)
        if hit and hit.group(2) not in ("while", "conditional", "call"):
            labels[hit.group(1)] = label(hit.group(3))
    with tempfile.TemporaryDirectory() as tmp:
        with jax.profiler.trace(tmp):
            jax.block_until_ready(run())
        data = jax.profiler.ProfileData.from_file(glob.glob(f"{tmp}/**/*.xplane.pb", recursive=True)[0])
    ns = collections.Counter()
    for plane in data.planes:
        for line in plane.lines:
            for ev in line.events:
                if ev.name in labels:
                    ns[labels[ev.name]] += ev.duration_ns
    total = sum(ns.values())
    return {k: v / total for k, v in ns.most_common()}
