"""identification.background_compile: a compilation started in a background
thread is the one the caller's later call uses."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from identification import background_compile as bc


@pytest.fixture
def on(monkeypatch):
    monkeypatch.delenv("EXDYN_BACKGROUND_COMPILE", raising=False)
    if not bc.enabled():
        pytest.skip("one CPU core: background compilation is off")


def test_signature_is_the_types_a_jitted_call_sees():
    a = {"x": jnp.zeros((3, 2)), "n": jnp.asarray(1)}
    assert bc.signature(a, 0.5) == bc.signature({"x": jnp.ones((3, 2)), "n": jnp.asarray(7)}, 2.0)  # values do not matter
    assert bc.signature(a, 0.5) != bc.signature({"x": jnp.zeros((3, 3)), "n": jnp.asarray(1)}, 0.5)  # shape
    assert bc.signature(a, 0.5) != bc.signature({"x": jnp.zeros((3, 2), jnp.float32), "n": jnp.asarray(1)}, 0.5)  # dtype
    assert bc.signature(a, 0.5) != bc.signature(a, jnp.asarray(0.5, jnp.float64))  # weak against strong type
    assert bc.signature(a, 0.5) != bc.signature([a["x"], a["n"]], 0.5)  # tree structure


def test_the_background_call_compiles_what_the_caller_then_runs(on):
    @jax.jit
    def f(x, k):
        return jnp.sin(x) * k + jnp.cumsum(x)

    x = jnp.linspace(0.0, 1.0, 17)
    key = ("test", bc.signature(x, 2.0))
    future = bc.start(key, lambda: jax.block_until_ready(f(jnp.zeros_like(x), 0.0)))
    assert bc.start(key, lambda: pytest.fail("a second start for a pending key runs nothing")) is future
    assert bc.wait(key) is True and bc.wait(key) is False  # collected once
    before = f._cache_size()
    np.testing.assert_allclose(f(x, 2.0), np.sin(x) * 2.0 + np.cumsum(x))
    assert f._cache_size() == before == 1  # nothing compiled in this thread


def test_the_thread_gets_the_callers_x64_setting(on):
    with jax.enable_x64(False):
        future = bc.start(("test", "x64", False), lambda: jnp.zeros(1).dtype)
        assert future.result() == jnp.float32
    assert bc.wait(("test", "x64", False))
    future = bc.start(("test", "x64", True), lambda: jnp.zeros(1).dtype)
    assert future.result() == jnp.float64  # the tests run in float64
    assert bc.wait(("test", "x64", True))


def test_a_failed_background_call_is_only_forgotten(on):
    def broken():
        raise ValueError("shapes do not match")

    bc.start(("test", "broken"), broken)
    assert bc.wait(("test", "broken")) is False
    assert bc.wait(("test", "never started")) is False


def test_turned_off_it_runs_nothing(monkeypatch):
    monkeypatch.setenv("EXDYN_BACKGROUND_COMPILE", "off")
    assert not bc.enabled()
    pending = bc.pending()
    future = bc.start(("test", "off"), lambda: pytest.fail("ran although turned off"))
    assert future.done() and future.result() is None
    assert bc.pending() == pending and bc.wait(("test", "off")) is False
