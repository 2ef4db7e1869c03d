"""The shared Levenberg-Marquardt (exdyn_jax/levenberg_marquardt.py) on problems with known answers."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from exdyn_jax import levenberg_marquardt as lm
from identification import block_normal as BN

jax.config.update("jax_enable_x64", True)


def test_linear_least_squares_equals_lstsq():
    """On ``A x - b`` the solution is numpy's least-squares solution, and the
    loop stops by its own tests well before the step limit."""
    rng = np.random.default_rng(0)
    A, b = rng.normal(size=(30, 6)), rng.normal(size=30)
    A_j, b_j = jnp.asarray(A), jnp.asarray(b)
    out = jax.jit(lambda x0: lm.least_squares(lambda x, _: A_j @ x - b_j, x0, None, lm.LMOptions()))(jnp.zeros(6))
    want = np.linalg.lstsq(A, b, rcond=None)[0]
    np.testing.assert_allclose(np.asarray(out.x), want, rtol=1e-10, atol=1e-12)
    r = A @ want - b
    np.testing.assert_allclose(float(out.cost), 0.5 * r @ r, rtol=1e-12)
    assert bool(out.converged) and int(out.steps) < 20 and int(out.accepted) >= 1


def test_rosenbrock_as_residuals_converges_from_the_classic_start():
    """Rosenbrock's function as the residuals ``(10 (y - x^2), 1 - x)``: from
    (-1.2, 1) the solver reaches (1, 1), the cost falls at every taken step."""
    res = lambda v, _: jnp.stack([10.0 * (v[1] - v[0] ** 2), 1.0 - v[0]])
    out = lm.least_squares(res, jnp.asarray([-1.2, 1.0]), None, lm.LMOptions(max_steps=200))
    np.testing.assert_allclose(np.asarray(out.x), [1.0, 1.0], rtol=0, atol=1e-10)
    assert float(out.cost) < 1e-20 and bool(out.converged)
    assert int(out.accepted) < int(out.steps) <= 200


def test_block_solve_equals_the_dense_solve():
    """BlockSolve and DenseSolve on the same random block-structured normal
    equations: the same step to 1e-10, the same diagonal, gradient and
    curvature, and the same trial from propose."""
    from test_block_normal import random_normal

    normal, H, g = random_normal(np.random.default_rng(5), w=7, n_p=4, n_s=3)
    dense = lm.DenseNormal(jnp.asarray(H), jnp.asarray(g))
    bs, ds = BN.BlockSolve(), lm.DenseSolve()
    n = H.shape[0]
    damping = jnp.asarray(np.random.default_rng(6).uniform(0.1, 2.0, n))
    a, b = np.asarray(bs.solve(normal, damping)), np.asarray(ds.solve(dense, damping))
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-10 * np.max(np.abs(b)))
    np.testing.assert_allclose(a, -np.linalg.solve(H + np.diag(np.asarray(damping)), g), rtol=0, atol=1e-10 * np.max(np.abs(b)))
    np.testing.assert_array_equal(np.asarray(bs.diagonal(normal)), np.diag(H))
    np.testing.assert_array_equal(np.asarray(bs.gradient(normal)), g)
    v = jnp.asarray(np.random.default_rng(7).normal(size=n))
    np.testing.assert_allclose(float(bs.curvature(normal, v)), float(np.asarray(v) @ H @ np.asarray(v)), rtol=1e-12)
    x = jnp.zeros(n)
    opts = lm.LMOptions(max_step=0.05)
    (tb, pb), (td, pd) = lm.propose(opts, bs, x, normal, 1e-2), lm.propose(opts, ds, x, dense, 1e-2)
    np.testing.assert_allclose(np.asarray(tb), np.asarray(td), rtol=0, atol=1e-10)
    np.testing.assert_allclose(float(pb), float(pd), rtol=1e-10)
    assert np.max(np.abs(np.asarray(tb))) <= 0.05  # clipped
    # held unknowns: the same in both forms, and they do not move
    held = jnp.asarray(np.arange(n) % 3 == 0)
    a = np.asarray(bs.solve(bs.hold(normal, held), damping))
    b = np.asarray(ds.solve(ds.hold(dense, held), damping))
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-10 * np.max(np.abs(b)))
    assert np.all(a[np.asarray(held)] == 0.0)


def test_a_rejected_step_raises_the_damping_and_a_taken_one_lowers_it():
    """Nielsen's rule: a rejected trial multiplies the damping by nu and
    doubles nu; a taken one divides it by at most 3 and resets nu. The fixed
    factors rule: times damping_up, divided by damping_down, floored."""
    opts = lm.LMOptions()
    ok, rho, actual = lm.acceptance(opts, 10.0, 12.0, 1.0)  # the cost rose
    assert not bool(ok) and float(actual) == -2.0
    lam, nu = lm.update_damping(opts, 1e-3, 2.0, ok, rho)
    assert float(lam) == 2e-3 and float(nu) == 4.0
    lam, nu = lm.update_damping(opts, lam, nu, False, 0.0)
    assert float(lam) == 8e-3 and float(nu) == 8.0
    ok, rho, _ = lm.acceptance(opts, 10.0, 9.0, 1.0)  # exactly as predicted: rho = 1
    assert bool(ok) and float(rho) == 1.0
    lam, nu = lm.update_damping(opts, 9e-3, nu, ok, rho)
    assert float(lam) == pytest.approx(3e-3, rel=1e-15) and float(nu) == 2.0
    ok, _, _ = lm.acceptance(opts, 10.0, 10.0 - 1e-5, 1.0)  # rho 1e-5 below accept_ratio 1e-4
    assert not bool(ok)
    assert not bool(lm.acceptance(opts, 10.0, float("nan"), 1.0)[0])
    fixed = lm.LMOptions(damping_rule="factors", damping_up=4.0, damping_down=3.0, damping_min=1e-7, accept_ratio=0.0)
    ok, rho, _ = lm.acceptance(fixed, 10.0, 10.0 - 1e-12, 5.0)  # any decrease is taken
    assert bool(ok)
    assert float(lm.update_damping(fixed, 1e-2, 2.0, False, rho)[0]) == 4e-2
    assert float(lm.update_damping(fixed, 1e-2, 2.0, True, rho)[0]) == 1e-2 / 3.0
    assert float(lm.update_damping(fixed, 2e-7, 2.0, True, rho)[0]) == 1e-7


def test_rejections_inside_the_loop_raise_the_damping():
    """From a point where the undamped step overshoots (a steep exponential),
    the loop rejects trials and raises the damping before it converges."""
    res = lambda v, _: jnp.exp(3.0 * v) - 1.0
    opts = lm.LMOptions(damping=1e-9, max_steps=100)
    out = lm.least_squares(res, jnp.asarray([2.0, -1.5]), None, opts)
    np.testing.assert_allclose(np.asarray(out.x), [0.0, 0.0], atol=1e-10)
    assert bool(out.converged) and int(out.accepted) < int(out.steps)  # some trials were rejected


def test_bounds_and_held_unknowns():
    """An upper bound that the unconstrained optimum violates: the solution
    sits on the bound and the free unknown is the constrained optimum; a
    held unknown stays at its start."""
    target = jnp.asarray([2.0, -1.0, 0.5])
    res = lambda v, _: jnp.concatenate([v - target, jnp.asarray([0.3 * (v[0] + v[1])])])
    upper = jnp.asarray([1.0, jnp.inf, jnp.inf])
    out = lm.least_squares(res, jnp.zeros(3), None, lm.LMOptions(), upper=upper)
    x = np.asarray(out.x)
    assert x[0] == 1.0
    # with v0 = 1 fixed: minimise (v1 + 1)^2 + 0.09 (1 + v1)^2 -> v1 = -1
    np.testing.assert_allclose(x[1:], [-1.0, 0.5], atol=1e-10)
    held = jnp.asarray([False, True, False])
    out = lm.least_squares(res, jnp.zeros(3), None, lm.LMOptions(), held=held)
    x = np.asarray(out.x)
    assert x[1] == 0.0
    # v0 minimises (v0 - 2)^2 + 0.09 v0^2
    np.testing.assert_allclose(x[0], 2.0 / 1.09, rtol=1e-10)
    np.testing.assert_allclose(x[2], 0.5, atol=1e-10)


def test_scaled_step_limit_keeps_the_direction():
    """``step_limit="scale"`` shrinks the whole step (its direction kept) until
    the largest entry is ``max_step``; ``"clip"`` clips each entry."""
    normal = lm.DenseNormal(jnp.eye(2), jnp.asarray([-4.0, -1.0]))
    scaled, _ = lm.propose(lm.LMOptions(max_step=1.0, step_limit="scale", diagonal_floor=0.0), lm.DenseSolve(), jnp.zeros(2),
                           normal, 0.0)
    np.testing.assert_allclose(np.asarray(scaled), [1.0, 0.25], rtol=1e-15)
    clipped, _ = lm.propose(lm.LMOptions(max_step=0.5), lm.DenseSolve(), jnp.zeros(2), normal, 0.0)
    np.testing.assert_allclose(np.asarray(clipped), [0.5, 0.5], rtol=1e-15)


def test_options_are_checked_and_are_a_pytree():
    with pytest.raises(ValueError, match="LMOptions.damping_rule"):
        lm.LMOptions(damping_rule="levenberg")
    with pytest.raises(ValueError, match="LMOptions.step_limit"):
        lm.LMOptions(step_limit="trust")
    with pytest.raises(ValueError, match="LMOptions.rtol"):
        lm.LMOptions(rtol=-1.0)
    with pytest.raises(ValueError, match="LMOptions.ptol"):
        lm.LMOptions(ptol=float("nan"))
    with pytest.raises(ValueError, match="LMOptions.damping_up"):
        lm.LMOptions(damping_up=1.0)
    leaves = jax.tree_util.tree_leaves(lm.LMOptions())
    assert 1e-10 in leaves and "nielsen" not in leaves
    # one compiled program for different tolerances
    f = jax.jit(lambda o, x0: lm.least_squares(lambda x, _: x - 1.0, x0, None, o).x)
    f(lm.LMOptions(rtol=1e-8), jnp.zeros(2))
    f(lm.LMOptions(rtol=1e-9), jnp.zeros(2))
    assert f._cache_size() == 1


def test_an_undetermined_direction_still_reaches_a_zero_residual():
    """Residuals that see only ``x0 + x1``: the fit reaches a zero residual (the
    step test ends it, ``ptol`` on or off), and the direction the residuals do
    not see is left where it started."""
    res = lambda v, _: jnp.stack([jnp.exp(v[0] + v[1]) - 2.0, jnp.sin(v[0] + v[1]) - jnp.sin(jnp.log(2.0)), v[2] ** 2 - 4.0])
    x0 = jnp.asarray([0.0, 1.5, 1.0])
    for opts in (lm.LMOptions(rtol=1e-8, atol=1e-8), lm.LMOptions(rtol=1e-8, atol=1e-8, ptol=1e-14)):
        out = lm.least_squares(res, x0, None, opts)
        x = np.asarray(out.x)
        assert float(out.cost) < 1e-20 and bool(out.converged) and int(out.steps) < 20
        np.testing.assert_allclose([x[0] + x[1], x[2]], [np.log(2.0), 2.0], rtol=1e-12)
        np.testing.assert_allclose(x[0] - x[1], -1.5, rtol=1e-12)


def test_ptol_ends_a_fit_with_a_nonzero_residual_at_its_minimum():
    """A noisy exponential decay: with step tolerances tighter than the
    rounding allows, the loop ends on its damping limit, not converged; with
    ``ptol`` it stops at the first taken step whose next trial promises at
    most ``ptol f``, converged, at the same minimum, in fewer steps."""
    rng = np.random.default_rng(3)
    t = jnp.linspace(0.0, 4.0, 40)
    y = jnp.asarray(2.0 * np.exp(-1.3 * np.asarray(t)) + 0.5 + 0.05 * rng.normal(size=40))
    res = lambda v, _: v[0] * jnp.exp(-v[1] * t) + v[2] - y
    x0 = jnp.asarray([1.0, 0.5, 0.0])
    tight = lm.least_squares(res, x0, None, lm.LMOptions(rtol=1e-14, atol=1e-14, max_steps=200))
    assert not bool(tight.converged) and int(tight.steps) < 200  # the damping limit ended it
    opts = lm.LMOptions(rtol=1e-14, atol=1e-14, ptol=1e-14, max_steps=200)
    out = lm.least_squares(res, x0, None, opts)
    assert bool(out.converged) and int(out.steps) < int(tight.steps)
    np.testing.assert_allclose(np.asarray(out.x), np.asarray(tight.x), rtol=1e-7)
    np.testing.assert_allclose(float(out.cost), float(tight.cost), rtol=1e-13)
    # where it stopped: the last step was taken and the next trial promises at most ptol f
    fun = lambda v: res(v, None)

    def evaluate(v):
        normal, cost = lm.dense_normal(jax.jacfwd(fun)(v), fun(v))
        return normal, cost, None

    state = lm.init(opts, x0, lm.DenseNormal(jnp.eye(3), jnp.zeros(3)))
    cost_fn = lambda v: 0.5 * (fun(v) @ fun(v))
    state = lm.advance(opts, lm.DenseSolve(), cost_fn, evaluate, state, 200)
    assert bool(state.converged) and int(state.steps) == int(out.steps)
    assert abs(float(state.predicted)) <= 1e-14 * float(state.cost)
    before = lm.advance(opts, lm.DenseSolve(), cost_fn, evaluate, lm.init(opts, x0, lm.DenseNormal(jnp.eye(3), jnp.zeros(3))),
                        int(out.steps) - 1)
    assert not bool(before.done) and abs(float(before.predicted)) > 1e-14 * float(before.cost)
