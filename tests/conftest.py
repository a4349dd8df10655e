"""Test set-up shared by every test module (and inherited by every process a test starts).

* XLA's scheduler flag (``configure_xla``), one host device, strict rank promotion, and the
  suite's code generation flag (``helpers.TEST_XLA_CODEGEN``: compiles in half the time).
* One persistent JAX compilation cache for the whole test run, in a fresh temporary folder:
  the pytest-xdist workers and the CLI processes the tests start load a program that another
  of them compiled instead of compiling it again (programs are the same, so are results). It
  never touches the user's own cache; the tests of the CLI's cache rules set their own
  environment. The folder is removed when the run ends.
* Each test file runs on one pytest-xdist worker (its own group); compiled programs are
  released after each module (memory).
"""

import os
import shutil
import tempfile

# Before JAX is imported: JAX reads these at import, and processes started by a test inherit them.
_CACHE = os.environ.get("DANCEESTIM_TEST_JAX_CACHE") or tempfile.mkdtemp(prefix="danceestim-test-jax-cache-")
_CACHE_OWNER = "DANCEESTIM_TEST_JAX_CACHE" not in os.environ  # this process made it (pytest's main process)
os.environ.update(DANCEESTIM_TEST_JAX_CACHE=_CACHE, JAX_COMPILATION_CACHE_DIR=_CACHE,
                  JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0", JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="-1")

from helpers import TEST_XLA_CODEGEN  # noqa: E402  (tests/ is on the path: pytest's rootdir conftest)

if "xla_cpu_use_fusion_emitters" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {TEST_XLA_CODEGEN}".strip()

from danceestim.runtime import configure_xla  # noqa: E402

configure_xla()  # the deadlock precaution; one host device (the tests' timings don't matter)

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

# Implicit rank promotion is an error in our code (MJX's internals are traced with it allowed,
# see sim.physics.mjx_step). Dtype promotion stays "standard": the engine mixes Python
# scalars with float32/float64 arrays on purpose (weak types keep the input dtype).
jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_numpy_dtype_promotion", "standard")
jax.config.update("jax_compilation_cache_dir", _CACHE)


@pytest.fixture
def rng():
    return np.random.default_rng(0)


@pytest.fixture
def user_errors():
    """Run a test as a user would: without jaxtyping's runtime shape checks.

    The suite runs with ``--jaxtyping-packages=danceestim,sim,beartype.beartype`` (pyproject),
    so every annotation is checked on every call and a wrong shape fails a test. Bad-input
    tests pin the errors *users* see (our own ``ValueError``/``TypeError`` naming the
    argument), which the annotation checks would otherwise pre-empt; they use this fixture.
    """
    import jaxtyping

    before = jaxtyping.config.jaxtyping_disable
    jaxtyping.config.update("jaxtyping_disable", True)
    try:
        yield
    finally:
        jaxtyping.config.update("jaxtyping_disable", before)


def _group(item) -> str:
    mark = item.get_closest_marker("xdist_group")
    return mark.args[0] if mark.args else mark.kwargs.get("name", "default")


def pytest_collection_modifyitems(config, items):
    """Every test file is one pytest-xdist group (``--dist loadgroup``) unless its tests name a
    group themselves (files that share a module's compiled programs). The groups with the most
    ``slow`` tests come first (``--no-loadscope-reorder``, pyproject): the workers take the
    long groups first and fill in with the short ones, so no long group starts last."""
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            item.add_marker(pytest.mark.xdist_group(item.path.stem))
    slow, first = {}, {}
    for i, item in enumerate(items):
        g = _group(item)
        first.setdefault(g, i)
        slow[g] = slow.get(g, 0) + (item.get_closest_marker("slow") is not None)
    items.sort(key=lambda item: (-slow[_group(item)], first[_group(item)]))  # stable: a file keeps its order


@pytest.fixture(scope="module", autouse=True)
def _release_compiled_programs():
    """Each module's compiled programs are dropped when it ends, so a worker's memory holds one
    module's programs, not the run's (another module needing one loads it from the run's cache)."""
    yield
    jax.clear_caches()


def pytest_unconfigure(config):
    if _CACHE_OWNER and not hasattr(config, "workerinput"):
        shutil.rmtree(_CACHE, ignore_errors=True)
