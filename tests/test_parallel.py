"""danceestim.parallel, the device layer, on its own: generic functions over chunks and
slices give what the function gives on the whole batch, placed on the first device."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from danceestim import parallel


def _scaled(batch, k):
    """A pure function of a chunk: each entry's own arithmetic (no op across entries)."""
    x, y = batch
    return {"s": x * k + jnp.sum(y, axis=-1), "n": -x}


@pytest.mark.parametrize("b, chunk, split", [(1, 4, 12), (5, 4, 12), (9, 4, 12), (7, 48, 5), (13, 2, 12)])
def test_map_chunks_is_the_function_on_the_whole_batch(b, chunk, split):
    rng = np.random.default_rng(b)
    batch = (jnp.asarray(rng.normal(size=(b, 3)), jnp.float32), jnp.asarray(rng.normal(size=(b, 3, 2)), jnp.float32))
    k = np.float32(2.0)
    got = parallel.map_chunks(_scaled, batch, k, devices="local", chunk=chunk, split=split)
    want = _scaled(batch, k)
    for name in want:
        np.testing.assert_array_equal(np.asarray(got[name]), np.asarray(want[name]))
        assert got[name].sharding.device_set == {jax.local_devices()[0]}
    empty = parallel.map_chunks(_scaled, jax.tree.map(lambda x: x[:0], batch), k, devices=None)
    assert empty["s"].shape == (0, 3)


def _tails(rep, windows):
    """A pure function whose windows axis (1) is a batch axis, moved last in its output."""
    return jnp.moveaxis(windows * rep[:, None, None], 1, -1)


@pytest.mark.parametrize("width, split", [(5, 16), (30, 16), (33, 4)])
def test_map_slices_is_the_function_on_the_whole_batch(width, split):
    rng = np.random.default_rng(width)
    rep = jnp.asarray(rng.normal(size=(2,)), jnp.float32)
    windows = rng.normal(size=(2, width, 3)).astype(np.float32)
    want = np.asarray(_tails(rep, jnp.asarray(windows)))
    cpu = jax.devices()[0]
    for batch in (windows, jnp.asarray(windows)):  # host data or device data
        got = parallel.map_slices(_tails, rep, batch, axis=1, devices=[cpu, cpu], split=split)
        np.testing.assert_array_equal(np.asarray(got), want)


@pytest.mark.usefixtures("user_errors")
def test_devices_argument():
    assert parallel.local_devices(None) == parallel.local_devices("local") == jax.local_devices()
    assert parallel.distinct([jax.devices()[0]] * 3) == [jax.devices()[0]]
    for bad in ([], "all", ["cpu:0"], 3):
        with pytest.raises(TypeError, match="devices must be a non-empty sequence of jax.Device or 'local'"):
            parallel.local_devices(bad)


def test_cpu_compiler_options_keep_what_this_xla_knows():
    got = parallel.cpu_compiler_options({"xla_cpu_use_fusion_emitters": True, "xla_cpu_no_such_option_here": 1})
    assert got == {"xla_cpu_use_fusion_emitters": True}  # the unknown option is dropped, not an error
    assert parallel.cpu_compiler_options({}) == {}
    f = jax.jit(lambda x: 2 * x, compiler_options=got)
    np.testing.assert_array_equal(np.asarray(f(jnp.arange(3.0))), [0.0, 2.0, 4.0])


def test_the_layer_imports_no_engine():
    """The device layer knows nothing of the algorithms it places."""
    import ast
    import inspect

    tree = ast.parse(inspect.getsource(parallel))
    names = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    names |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    assert not {m for m in names if m and m.startswith("danceestim")}, names
