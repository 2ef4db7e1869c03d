import jax
import jax.numpy as jnp
import numpy as np

from jax.test_util import check_grads

from exdyn_jax.trig import atan2, inv_sqrt, primal_identity, runtime_identity, sincos, vector_sqrt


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


def test_atan2_matches_numpy_to_an_ulp_in_every_quadrant():
    rng = np.random.default_rng(0)
    y = rng.normal(size=100000) * 10.0 ** rng.uniform(-6, 6, 100000)
    x = rng.normal(size=100000) * 10.0 ** rng.uniform(-6, 6, 100000)
    got, want = np.asarray(jax.jit(atan2)(y, x)), np.arctan2(y, x)
    assert np.all(np.abs(got - want) <= np.spacing(np.abs(want)))
    edges = (np.array([0.0, -0.0, 1.0, -1.0, 0.0, 2.0, 1.0, 0.0, -0.0, 3.0]),
             np.array([0.0, 0.0, 0.0, 0.0, -1.0, np.inf, 1.0, -0.0, -2.0, -3.0]))
    np.testing.assert_array_equal(np.asarray(atan2(*edges)), np.arctan2(*edges))
    assert np.isnan(atan2(np.nan, 1.0)) and np.isnan(atan2(1.0, np.nan))


def test_atan2_derivative_and_float32():
    y, x = jnp.asarray([0.3, -2.0, 1e-3]), jnp.asarray([-0.7, 0.5, 4.0])
    dy, dx = jax.vmap(jax.grad(atan2, argnums=(0, 1)))(y, x)
    np.testing.assert_allclose(dy, x / (x * x + y * y), rtol=1e-15)
    np.testing.assert_allclose(dx, -y / (x * x + y * y), rtol=1e-15)
    t = jnp.linspace(-3.0, 3.0, 10001, dtype=jnp.float32)
    a = atan2(jnp.sin(t), jnp.cos(t))
    assert a.dtype == jnp.float32
    np.testing.assert_allclose(a, np.arctan2(np.sin(np.asarray(t, np.float64)), np.cos(np.asarray(t, np.float64))), atol=4e-7)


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


def _compiled_ops(fn, x):
    return jax.jit(fn).lower(x).compile().as_text()


def test_inv_sqrt_is_the_reciprocal_root_without_an_rsqrt_in_float64():
    """Within 2 ulp of 1/sqrt in both precisions; in float64 the compiled program
    holds no rsqrt (XLA:CPU leaves float64 rsqrt scalar without AVX-512), also
    where XLA would rewrite a division by the root."""
    x = np.geomspace(1e-300, 1e300, 100001)
    want = 1.0 / np.sqrt(x)
    got = np.asarray(jax.jit(inv_sqrt)(jnp.asarray(x)))
    assert np.all(np.abs(got - want) <= 2 * np.spacing(want))
    x32 = np.geomspace(1e-30, 1e30, 10001).astype(np.float32)
    got32 = np.asarray(jax.jit(inv_sqrt)(jnp.asarray(x32)))
    assert got32.dtype == np.float32
    np.testing.assert_allclose(got32, 1.0 / np.sqrt(x32.astype(np.float64)), rtol=3e-7)
    x = jnp.linspace(0.5, 2.0, 64)
    assert " rsqrt(" not in _compiled_ops(lambda v: 3.0 * inv_sqrt(v), x)
    assert " rsqrt(" in _compiled_ops(lambda v: 3.0 / jnp.sqrt(v), x)  # what inv_sqrt avoids
    check_grads(inv_sqrt, (x,), order=2, modes=("fwd", "rev"))


def test_vector_sqrt_differentiates_without_an_rsqrt_in_float64():
    x = jnp.linspace(0.1, 9.0, 64)
    np.testing.assert_array_equal(np.asarray(vector_sqrt(x)), np.sqrt(np.asarray(x)))
    np.testing.assert_allclose(jax.vmap(jax.grad(vector_sqrt))(x), 0.5 / np.sqrt(np.asarray(x)), rtol=4e-16)
    check_grads(vector_sqrt, (x,), order=2, modes=("fwd", "rev"))
    tangent = lambda v: jax.jvp(vector_sqrt, (v,), (jnp.ones_like(v),))[1]
    assert " rsqrt(" not in _compiled_ops(tangent, x)
    assert " rsqrt(" in _compiled_ops(lambda v: jax.jvp(jnp.sqrt, (v,), (jnp.ones_like(v),))[1], x)
    x32 = x.astype(jnp.float32)
    np.testing.assert_allclose(jax.vmap(jax.grad(vector_sqrt))(x32), 0.5 / np.sqrt(np.asarray(x, np.float64)), rtol=3e-7)
