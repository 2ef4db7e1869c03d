"""identification.sample_chunks: per-sample programs on fixed-size chunks."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from identification.sample_chunks import in_chunks, per_sample_leaves


def test_chunks_give_the_whole_call_and_compile_once():
    calls = []

    @jax.jit
    def fn(shared, part):
        x, y = part
        calls.append(x.shape)  # at tracing only
        return {"sum": x + shared * y[:, None], "norm": jnp.sum(x**2, axis=1)}

    rng = np.random.default_rng(0)
    for n in (1, 4, 5, 11):  # one chunk, exactly full, padded, three chunks
        x, y = rng.normal(size=(n, 2)), rng.normal(size=n)
        out = in_chunks(fn, 3.0, (x, y), n, chunk=4)
        np.testing.assert_array_equal(out["sum"], x + 3.0 * y[:, None])
        np.testing.assert_allclose(out["norm"], np.sum(x**2, axis=1), rtol=1e-15)
        assert isinstance(out["sum"], np.ndarray) and out["sum"].shape == (n, 2)
    assert calls == [(4, 2)]  # one trace for every n
    empty = in_chunks(fn, 3.0, (np.zeros((0, 2)), np.zeros(0)), 0, chunk=4)
    assert empty["sum"].shape == (0, 2) and empty["norm"].shape == (0,)


def test_per_sample_leaves_repeats_scalars_only():
    tree = {"a": 2.0, "b": np.arange(3.0)}
    out = per_sample_leaves(tree, 3)
    np.testing.assert_array_equal(out["a"], [2.0, 2.0, 2.0])
    np.testing.assert_array_equal(out["b"], [0.0, 1.0, 2.0])
    assert per_sample_leaves(None, 3) is None
