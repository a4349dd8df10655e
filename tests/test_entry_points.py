"""Every experiment entry point sets its process up the same way (``experiments.startup.set_up_process``):
``python -m`` of each experiment module with a ``__main__`` block and every command of the ``danceestim``
script; and JAX's and MJX's private names are read in one function each."""

import argparse
import ast
import json
import pathlib
import subprocess
import sys
import warnings

import jax.numpy as jnp

from danceestim import runtime
from danceestim.experiments import parser, startup

REPO = pathlib.Path(__file__).resolve().parents[1]
EXPERIMENTS = REPO / "experiments"
SETUP = "set_up_process"


def _is_main_guard(node: ast.AST) -> bool:
    return (isinstance(node, ast.If) and isinstance(node.test, ast.Compare)
            and isinstance(node.test.left, ast.Name) and node.test.left.id == "__name__"
            and any(isinstance(c, ast.Constant) and c.value == "__main__" for c in node.test.comparators))


def _called_names(node: ast.AST) -> set[str]:
    """The plain names called anywhere under ``node`` (``f(...)``, not ``x.f(...)``)."""
    return {n.func.id for n in ast.walk(node) if isinstance(n, ast.Call) and isinstance(n.func, ast.Name)}


def _main_modules() -> dict[str, ast.Module]:
    found = {}
    for path in sorted(EXPERIMENTS.rglob("*.py")):
        tree = ast.parse(path.read_text())
        if any(_is_main_guard(n) for n in tree.body):
            found[".".join(("danceestim",) + path.relative_to(REPO).with_suffix("").parts)] = tree
    return found


def test_every_main_block_goes_through_the_one_set_up():
    """Each ``__main__`` block is ``main(program=True)`` (maybe inside ``sys.exit``), and ``main``
    reaches ``set_up_process`` through the module's own functions; no experiment module sets XLA
    flags or the compilation cache any other way."""
    modules = _main_modules()
    assert {"danceestim.experiments.cli", "danceestim.experiments.demo",
            "danceestim.experiments.calibrate"} <= set(modules)
    for name, tree in modules.items():
        [guard] = [n for n in tree.body if _is_main_guard(n)]
        [stmt] = guard.body
        call = stmt.value if isinstance(stmt, ast.Expr) else None
        if isinstance(call, ast.Call) and isinstance(call.func, ast.Attribute) and call.func.attr == "exit":
            [call] = call.args
        assert isinstance(call, ast.Call) and isinstance(call.func, ast.Name) and call.func.id == "main", name
        assert [(k.arg, getattr(k.value, "value", None)) for k in call.keywords] == [("program", True)], name
        functions = {n.name: n for n in tree.body if isinstance(n, ast.FunctionDef)}
        seen, todo = set(), ["main"]
        while todo:
            fn = todo.pop()
            if fn in seen or fn not in functions:
                continue
            seen.add(fn)
            todo.extend(_called_names(functions[fn]))
        assert any(SETUP in _called_names(functions[f]) for f in seen), f"{name}: main never calls {SETUP}"
    for path in sorted(EXPERIMENTS.rglob("*.py")):
        if path.name == "startup.py":
            continue
        tree = ast.parse(path.read_text())
        calls = _called_names(tree) | {n.func.attr for n in ast.walk(tree)
                                       if isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute)}
        assert not calls & {"configure_xla", "use_compile_cache", "setup"}, f"{path.name}: a set-up of its own"


def test_every_command_takes_no_compile_cache():
    """The CLI sets every command up with ``compile_cache=not args.no_compile_cache``; so every
    command has the option, ``python -m danceestim.experiments.calibrate`` too."""
    ap = parser.build_parser()
    [sub] = [a for a in ap._actions if isinstance(a, argparse._SubParsersAction)]
    for name, cmd in sub.choices.items():
        assert "no_compile_cache" in {a.dest for a in cmd._actions}, name
    assert "no_compile_cache" in {a.dest for a in parser.calibrate_parser()._actions}


_PROBE = r"""
import json, runpy, sys
from danceestim.runtime import configure_xla
configure_xla()
from danceestim.experiments import startup

calls = []
class Stop(Exception):
    pass
def fake(*, compile_cache=True):
    calls.append(compile_cache)
    raise Stop
startup.set_up_process = fake  # before anything imports it

def reached(run):
    n = len(calls)
    try:
        run()
    except Stop:
        pass
    return calls[n:]

out = {}
for module in MODULES:
    for extra in ([], ["--no-compile-cache"]):
        argv = ["calibrate"] if module.endswith(".cli") else []
        sys.argv = [module] + argv + extra
        out[f"{module} {' '.join(argv + extra)}".strip()] = reached(
            lambda: runpy.run_module(module, run_name="__main__", alter_sys=True))
from danceestim.experiments import cli
for command in COMMANDS:
    for extra in ([], ["--no-compile-cache"]):
        out[f"danceestim {command} {' '.join(extra)}".strip()] = reached(
            lambda: cli.main([command] + extra, program=True))
print(json.dumps(out))
"""


def test_each_entry_point_sets_up_once_with_its_cache_option():
    """One process runs every ``__main__`` block and every command as a program, with
    ``set_up_process`` replaced by a probe that stops the run: each calls it exactly once, before
    any work, with the cache on unless ``--no-compile-cache``."""
    ap = parser.build_parser()
    [sub] = [a for a in ap._actions if isinstance(a, argparse._SubParsersAction)]
    commands, modules = sorted(sub.choices), sorted(_main_modules())
    code = _PROBE.replace("MODULES", repr(modules)).replace("COMMANDS", repr(commands))
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout.strip().splitlines()[-1])
    assert len(got) == 2 * (len(modules) + len(commands))
    for entry, calls in got.items():
        assert calls == [not entry.endswith("--no-compile-cache")], (entry, calls)


def test_set_up_process_is_the_library_setup(monkeypatch, capsys):
    """The CLI's set-up is ``danceestim.setup`` (one code path), its warnings one line each."""
    done = []

    def fake(**kw):
        done.append(kw)
        warnings.warn("compilation cache off: because", RuntimeWarning, stacklevel=2)
        return runtime.Setup(host_devices=2, xla_flags="", compile_cache="folder", flags_in_effect=True)

    monkeypatch.setattr(runtime, "setup", fake)
    assert startup.set_up_process(compile_cache=False) == "folder"
    assert done == [{"host_devices": "auto", "compile_cache": False}]
    assert capsys.readouterr().err == "danceestim: warning: compilation cache off: because\n"


def test_backends_started_after_a_computation():
    jnp.ones(2).block_until_ready()
    assert runtime.backends_started() is True


def _private_uses(tree: ast.AST, where: str = "<module>"):
    """``(function, line)`` of each import from ``jax._src`` and each ``_impl`` attribute (or
    ``getattr`` name) under ``tree``, by the innermost function around it."""
    for node in ast.iter_child_nodes(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            yield from _private_uses(node, node.name)
            continue
        if ((isinstance(node, ast.ImportFrom) and (node.module or "").startswith("jax._src"))
                or (isinstance(node, ast.Import) and any(a.name.startswith("jax._src") for a in node.names))
                or (isinstance(node, ast.Attribute) and node.attr == "_impl")
                or (isinstance(node, ast.Constant) and node.value == "_impl")):
            yield where, node.lineno
        yield from _private_uses(node, where)


def test_private_jax_and_mjx_names_are_read_in_one_function_each():
    """``jax._src`` only in ``runtime.backends_started`` (JAX has no public check), an MJX
    ``Data._impl`` only in ``sim.physics._constraint_rows`` (MJX has no public field)."""
    found = set()
    for folder in ("danceestim", "sim", "experiments", "benchmarks"):
        for path in sorted((REPO / folder).rglob("*.py")):
            for fn, _ in _private_uses(ast.parse(path.read_text())):
                found.add((path.relative_to(REPO).as_posix(), fn))
    assert found == {("danceestim/runtime.py", "backends_started"), ("sim/physics.py", "_constraint_rows")}
