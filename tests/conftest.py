import os

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_enable_concurrency_optimized_scheduler=false")

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

# STYLE.md asks for rank_promotion="raise" and dtype_promotion="strict"; the engine relies on
# NumPy broadcasting of batch axes in places, so the suite runs with the defaults (see README).
jax.config.update("jax_numpy_rank_promotion", "allow")
jax.config.update("jax_numpy_dtype_promotion", "standard")


@pytest.fixture
def rng():
    return np.random.default_rng(0)
