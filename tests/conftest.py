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
