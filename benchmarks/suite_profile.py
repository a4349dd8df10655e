"""Where the test suite's time goes: XLA compile, trace and lowering seconds per test and per program.

Two parts in one file:

* a pytest plugin: every pytest process (each pytest-xdist worker) listens to ``jax.monitoring``'s
  backend-compile events (loads from the persistent compilation cache told apart by the
  ``cache_hits`` event just before them), trace and lowering events, tags each with the
  running test, and writes ``<folder>/<worker>.json`` when it ends. Processes a test starts
  (the CLI, the notebook's kernel, ``jax.distributed``) are not seen.
* a script: merges the workers' files with pytest's ``--durations=0`` report and prints the
  time per test file (wall, compile, cache loads, trace) and the programs that cost the most
  compile time, and writes the tables as JSON.

Run (the suite as the README runs it, then the report)::

    PYTHONPATH=benchmarks SUITE_PROFILE_DIR=results/suite_profile \\
        python -m pytest -n auto -p suite_profile --durations=0 > results/suite_durations.txt
    python benchmarks/suite_profile.py results/suite_profile results/suite_durations.txt

writes ``results/bench_suite_profile.json`` (``--out``).
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import pathlib
import re

_BACKEND = "/jax/core/compile/backend_compile_duration"
_TRACE = ("/jax/core/compile/jaxpr_trace_duration", "/jax/core/compile/jaxpr_to_mlir_module_duration")
_HIT = "/jax/compilation_cache/cache_hits"
_STATE = {"test": "<collection>", "hit": False}
_EVENTS: list[tuple[str, str, str, float]] = []  # (test, kind, program, seconds); kind: compile, load, trace


def _on_duration(event: str, duration: float, **kw) -> None:
    if event == _BACKEND:
        _EVENTS.append((_STATE["test"], "load" if _STATE["hit"] else "compile", str(kw.get("fun_name")), duration))
        _STATE["hit"] = False
    elif event in _TRACE:
        _EVENTS.append((_STATE["test"], "trace", str(kw.get("fun_name")), duration))


def _on_event(event: str, **_) -> None:
    if event == _HIT:
        _STATE["hit"] = True


# ------------------------------------------------------------------------------ pytest plugin
def pytest_configure(config) -> None:
    import jax.monitoring

    jax.monitoring.register_event_duration_secs_listener(_on_duration)
    jax.monitoring.register_event_listener(_on_event)


def pytest_runtest_logstart(nodeid, location) -> None:
    _STATE["test"] = nodeid


def pytest_unconfigure(config) -> None:
    folder = pathlib.Path(os.environ.get("SUITE_PROFILE_DIR", "results/suite_profile"))
    folder.mkdir(parents=True, exist_ok=True)
    worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
    (folder / f"{worker}.json").write_text(json.dumps(_EVENTS))


# ------------------------------------------------------------------------------ report
def _durations(path: pathlib.Path) -> dict[str, float]:
    """Seconds per test (setup + call + teardown) from pytest's ``--durations=0`` report."""
    out: dict[str, float] = collections.defaultdict(float)
    for line in path.read_text().splitlines():
        m = re.match(r"\s*([\d.]+)s (?:call|setup|teardown)\s+(\S+)", line)
        if m:
            out[m.group(2)] += float(m.group(1))
    return dict(out)


def report(folder: pathlib.Path, durations: pathlib.Path | None, top: int) -> dict:
    events = [tuple(e) for f in sorted(folder.glob("*.json")) for e in json.loads(f.read_text())]
    per_file: dict[str, dict[str, float]] = collections.defaultdict(lambda: collections.defaultdict(float))
    per_program: dict[str, dict] = collections.defaultdict(lambda: {"compiles": 0, "compile_s": 0.0, "files": set()})
    for test, kind, program, seconds in events:
        file = test.split("::")[0]
        per_file[file][f"{kind}_s"] += seconds
        per_file[file][f"{kind}s"] += 1
        if kind == "compile":
            p = per_program[program]
            p["compiles"] += 1
            p["compile_s"] += seconds
            p["files"].add(file)
    wall = collections.defaultdict(float)
    for test, seconds in (_durations(durations) if durations else {}).items():
        wall[test.split("::")[0]] += seconds
    files = sorted(set(per_file) | set(wall), key=lambda f: -(wall.get(f, 0.0) or per_file[f]["compile_s"]))
    rows = [{"file": f, "wall_s": round(wall.get(f, 0.0), 1), "compile_s": round(per_file[f]["compile_s"], 1),
             "compiles": int(per_file[f]["compiles"]), "loads": int(per_file[f]["loads"]),
             "trace_s": round(per_file[f]["trace_s"], 1)} for f in files]
    programs = sorted(per_program.items(), key=lambda kv: -kv[1]["compile_s"])[:top]
    prog_rows = [{"program": k, "compiles": v["compiles"], "compile_s": round(v["compile_s"], 1),
                  "files": sorted(v["files"])} for k, v in programs]
    print(f"{'wall s':>7} {'compile s':>9} {'compiles':>8} {'loads':>6} {'trace s':>7}  file")
    for r in rows:
        print(f"{r['wall_s']:7.1f} {r['compile_s']:9.1f} {r['compiles']:8d} {r['loads']:6d} {r['trace_s']:7.1f}  "
              f"{r['file']}")
    print(f"total: wall {sum(r['wall_s'] for r in rows):.0f} s, compile {sum(r['compile_s'] for r in rows):.0f} s, "
          f"trace + lowering {sum(r['trace_s'] for r in rows):.0f} s (in the pytest processes)")
    print(f"\n{'compile s':>9} {'compiles':>8}  program (files)")
    for r in prog_rows:
        print(f"{r['compile_s']:9.1f} {r['compiles']:8d}  {r['program']} (in {len(r['files'])} test files)")
    return {"files": rows, "programs": prog_rows}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("folder", type=pathlib.Path, help="the plugin's folder (SUITE_PROFILE_DIR)")
    ap.add_argument("durations", type=pathlib.Path, nargs="?", help="pytest's output with --durations=0")
    ap.add_argument("--top", type=int, default=15, help="programs listed")
    ap.add_argument("--out", default="results/bench_suite_profile.json")
    args = ap.parse_args(argv)
    payload = report(args.folder, args.durations, args.top)
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(payload, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
