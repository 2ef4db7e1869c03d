import jax
import jax.numpy as jnp
import numpy as np

from exdyn_jax._trig import primal_identity, runtime_identity, sincos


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


def _cond_outputs(fn, *args):
    """Output counts of the conds in ``fn``'s jaxpr."""
    return [len(e.outvars) for e in jax.make_jaxpr(fn)(*args).eqns if e.primitive.name == "cond"]


def test_primal_identity_materialises_values_and_passes_tangents():
    """Both identities return their input (and its tangent) exactly; the
    run-time one puts values and tangents through its cond, the primal one only
    the values, and is transposed (reverse mode) as the identity."""
    flag, x, t = jnp.asarray(True), jnp.asarray([1.5, -2.0]), jnp.asarray([0.25, 4.0])
    for identity in (runtime_identity, primal_identity):
        y, ty = jax.jvp(lambda v, i=identity: i(flag, jnp.sin(v)), (x,), (t,))
        np.testing.assert_array_equal(np.asarray(y), np.sin(np.asarray(x)))
        np.testing.assert_array_equal(np.asarray(ty), np.cos(np.asarray(x)) * np.asarray(t))
    jvp_of = lambda identity: lambda v, tv: jax.jvp(lambda u: identity(flag, u), (v,), (tv,))  # noqa: E731
    assert _cond_outputs(jvp_of(runtime_identity), x, t) == [2]  # value and tangent
    assert _cond_outputs(jvp_of(primal_identity), x, t) == [1]  # the value only
    g = jax.grad(lambda v: jnp.sum(primal_identity(flag, v) ** 2))(x)
    np.testing.assert_array_equal(np.asarray(g), 2 * np.asarray(x))
