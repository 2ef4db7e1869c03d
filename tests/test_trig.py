import jax
import jax.numpy as jnp
import numpy as np

from exdyn_jax._trig import sincos


def test_sincos_matches_numpy_to_an_ulp_over_joint_angles():
    x = np.linspace(-20.0, 20.0, 200001)
    s, c = (np.asarray(v) for v in sincos(jnp.asarray(x)))
    np.testing.assert_allclose(s, np.sin(x), rtol=0, atol=4e-16)
    np.testing.assert_allclose(c, np.cos(x), rtol=0, atol=4e-16)


def test_sincos_derivatives_are_cos_and_minus_sin():
    x = jnp.linspace(-7.0, 7.0, 1001)
    ds = jax.vmap(jax.grad(lambda t: sincos(t)[0]))(x)
    dc = jax.vmap(jax.grad(lambda t: sincos(t)[1]))(x)
    np.testing.assert_allclose(ds, np.cos(x), atol=1e-15)
    np.testing.assert_allclose(dc, -np.sin(x), atol=1e-15)


def test_sincos_float32():
    x = jnp.linspace(-6.0, 6.0, 10001, dtype=jnp.float32)
    s, c = sincos(x)
    assert s.dtype == jnp.float32
    np.testing.assert_allclose(s, np.sin(np.asarray(x, np.float64)), atol=3e-7)
