"""Block-tridiagonal normal equations of multiple shooting (identification/block_normal.py),
against dense linear algebra."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from exdyn_jax import scenario as sc
from exdyn_jax.records import record_from_simulation
from exdyn_jax.simulation import simulate
from exdyn_jax.soil_classes import soil_preset
from identification import block_normal as BN
from identification import simulation_error as S
from identification.data import log_from_record
from identification.options import Prior, Shooting


def random_normal(rng, w=9, n_p=5, n_s=4):
    """A random BlockNormal whose dense form is symmetric positive definite."""
    J = rng.normal(size=(3 * (n_p + w * n_s), n_p + w * n_s))
    # zero out the couplings a multiple-shooting Jacobian cannot have: state w with state v, |w - v| > 1
    H = J.T @ J
    for a in range(w):
        for b in range(w):
            if abs(a - b) > 1:
                H[n_p + a * n_s:n_p + (a + 1) * n_s, n_p + b * n_s:n_p + (b + 1) * n_s] = 0.0
    H = H + (n_p + w * n_s) * 3.0 * np.eye(H.shape[0])  # still positive definite after the cut
    g = rng.normal(size=H.shape[0])
    blk = lambda a, b: H[n_p + a * n_s:n_p + (a + 1) * n_s, n_p + b * n_s:n_p + (b + 1) * n_s]
    normal = BN.BlockNormal(
        hpp=jnp.asarray(H[:n_p, :n_p]),
        hps=jnp.asarray(np.stack([H[:n_p, n_p + a * n_s:n_p + (a + 1) * n_s] for a in range(w)])),
        hss=jnp.asarray(np.stack([blk(a, a) for a in range(w)])),
        hsn=jnp.asarray(np.stack([blk(a, a + 1) if a + 1 < w else np.zeros((n_s, n_s)) for a in range(w)])),
        gp=jnp.asarray(g[:n_p]), gs=jnp.asarray(g[n_p:].reshape(w, n_s)),
    )
    return normal, H, g


@pytest.mark.slow
def test_dense_matvec_and_solve_match_dense_algebra():
    rng = np.random.default_rng(3)
    normal, H, g = random_normal(rng)
    Hd, gd = BN.dense(normal)
    np.testing.assert_array_equal(Hd, H)
    np.testing.assert_array_equal(gd, g)
    n_p, (w, n_s) = normal.hpp.shape[0], normal.gs.shape
    v = rng.normal(size=H.shape[0])
    hp, hs = BN.matvec(normal, jnp.asarray(v[:n_p]), jnp.asarray(v[n_p:].reshape(w, n_s)))
    np.testing.assert_allclose(np.concatenate([hp, np.ravel(hs)]), H @ v, rtol=1e-12, atol=1e-10)
    damp = np.abs(rng.normal(size=H.shape[0]))
    dp, ds = jax.jit(BN.solve)(normal, jnp.asarray(damp[:n_p]), jnp.asarray(damp[n_p:].reshape(w, n_s)))
    want = -np.linalg.solve(H + np.diag(damp), g)
    np.testing.assert_allclose(np.concatenate([dp, np.ravel(ds)]), want, rtol=1e-10, atol=1e-12)


def test_tridiagonal_solve_with_uncoupled_windows():
    """A zero coupling block (two logs, no continuity between them) splits the system."""
    rng = np.random.default_rng(4)
    normal, H, _ = random_normal(rng, w=6, n_p=2, n_s=3)
    hsn = normal.hsn.at[2].set(0.0)
    T = np.asarray(BN.dense(normal._replace(hsn=hsn))[0])[2:, 2:]
    rhs = rng.normal(size=(6, 3, 2))
    x = BN.tridiagonal_solve(normal.hss, hsn, jnp.asarray(rhs))
    np.testing.assert_allclose(np.asarray(x).reshape(18, 2), np.linalg.solve(T, rhs.reshape(18, 2)), rtol=1e-10, atol=1e-12)


@pytest.fixture(scope="module")
def two_log_problem(nominal):
    """A simulation-error problem of two logs (windows linked within a log, not
    across), with a soil: continuity, pin and prior rows all present."""
    soil = dataclasses.replace(soil_preset("dry_sand"), mu=np.float64(0.4), N=np.float64(2000.0))
    scen = sc.paper_scenario("second-order")
    contact = dataclasses.replace(scen.contact, velocity_scale=np.float64(0.2))
    scen = dataclasses.replace(scen, soil=soil, contact=contact, rate=200.0, duration=1.0)
    res = simulate(scen.machine, soil, contact, scen.controller, sc.plan_reference(scen))
    rec = record_from_simulation(scen.machine, res, sample_rate=200.0, noise_q_std=0.0, pressure_noise_rel=0.0, use_pressures=False,
                                 ground_height=float(contact.ground_height))
    log = log_from_record(rec, machine=nominal, contact=contact)
    return S.simulation_problem(nominal, [log, log], soil=soil, contact=contact, shooting=Shooting(window_s=0.1), prior=Prior(0.5))


@pytest.mark.slow
def test_assembled_blocks_equal_the_dense_normal_equations(two_log_problem):
    """Random window blocks (rows, end states, Jacobians): the block assembly
    gives exactly the dense J^T J, J^T r and cost of the solver's previous
    dense assembly."""
    problem = two_log_problem
    link = np.asarray(problem.link)
    assert link.sum() < problem.n_windows - 1 and np.asarray(problem.first).sum() == 2
    rng = np.random.default_rng(5)
    w, n_s, n_p, r = problem.n_windows, problem.n_state, problem.n_parameters, problem.n_samples * 3
    x = S.initial_unknowns(problem) + 0.01 * jnp.asarray(rng.normal(size=problem.n_unknowns))
    blocks = (jnp.asarray(rng.normal(size=(w, r))), jnp.asarray(rng.normal(size=(w, n_s))),
              jnp.asarray(rng.normal(size=(w, r + n_s, n_p + n_s))))
    H, g, cost = jax.jit(S._assemble)(problem, x, blocks)
    normal, cost_b = jax.jit(S._assemble_blocks)(problem, x, blocks)
    Hb, gb = BN.dense(normal)
    scale = float(jnp.max(jnp.abs(H)))
    np.testing.assert_allclose(Hb, H, rtol=1e-12, atol=1e-12 * scale)
    np.testing.assert_allclose(gb, g, rtol=1e-12, atol=1e-12 * float(jnp.max(jnp.abs(g))))
    np.testing.assert_allclose(cost_b, cost, rtol=1e-13)


def _dense_jacobian(problem, blocks):
    """``(J_p, J_s)`` of the dense Jacobian from window blocks: the data rows of
    window ``w`` against ``(p, s_w)``, then the continuity, pin and prior rows."""
    w, n_s, n_p, r = problem.n_windows, problem.n_state, problem.n_parameters, problem.n_samples * 3
    jac = np.asarray(blocks[2])
    data = np.zeros((w * r, n_p + w * n_s))
    for i in range(w):
        data[i * r:(i + 1) * r, :n_p] = jac[i, :r, :n_p]
        data[i * r:(i + 1) * r, n_p + i * n_s:n_p + (i + 1) * n_s] = jac[i, :r, n_p:]
    J = np.concatenate([data, np.asarray(S._extra_jacobian(problem, blocks[2][:, r:]))])
    return J[:, :n_p], J[:, n_p:]


@pytest.mark.slow
def test_projection_off_the_states_equals_dense_least_squares(two_log_problem):
    """The uncertainty's projected parameter columns ``J_p - J_s X`` (block
    tridiagonal solve) equal the dense least-squares projection."""
    problem = two_log_problem
    rng = np.random.default_rng(6)
    w, n_s, n_p, r = problem.n_windows, problem.n_state, problem.n_parameters, problem.n_samples * 3
    x = S.initial_unknowns(problem)
    blocks = (jnp.asarray(rng.normal(size=(w, r))), jnp.asarray(rng.normal(size=(w, n_s))),
              jnp.asarray(rng.normal(size=(w, r + n_s, n_p + n_s))))
    red, r_data = S._marginal_jacobian(problem, blocks, x)
    Jp, Js = _dense_jacobian(problem, blocks)
    want = Jp - Js @ np.linalg.lstsq(Js, Jp, rcond=None)[0]
    assert red.shape == want.shape
    np.testing.assert_allclose(red, want, rtol=1e-9, atol=1e-9 * np.abs(Jp).max())
    np.testing.assert_array_equal(r_data, np.asarray(blocks[0]).reshape(-1))


def test_projection_with_cut_lengths_that_act_on_nothing(two_log_problem):
    """A run of windows in free air after a left-out window (not linked to its
    predecessor, no pin row): their common cut-length shift moves no row, so
    the states' normal matrix is singular. The projection is still the dense
    least-squares one, and finite."""
    w0 = two_log_problem.n_windows
    link = np.asarray(two_log_problem.link).copy()
    link[2] = 0.0  # window 3 follows a gap
    problem = dataclasses.replace(two_log_problem, link=jnp.asarray(link))
    rng = np.random.default_rng(7)
    w, n_s, n_p, r = w0, problem.n_state, problem.n_parameters, problem.n_samples * 3
    x = S.initial_unknowns(problem)
    jac = rng.normal(size=(w, r + n_s, n_p + n_s))
    free_air = np.arange(w) >= 3
    free_air &= np.asarray(problem.log_index) == problem.log_index[3]  # to the end of that log
    jac[free_air, :, n_p + 6] = 0.0  # the cut length moves no angle and no other end state ...
    jac[free_air, r + 6, :] = 0.0
    jac[free_air, r + 6, n_p + 6] = 1.0  # ... and comes out as it went in
    blocks = (jnp.asarray(rng.normal(size=(w, r))), jnp.asarray(rng.normal(size=(w, n_s))), jnp.asarray(jac))
    red, _ = S._marginal_jacobian(problem, blocks, x)
    Jp, Js = _dense_jacobian(problem, blocks)
    assert np.linalg.matrix_rank(Js) < Js.shape[1]  # the shift is a null direction of the states
    want = Jp - Js @ np.linalg.lstsq(Js, Jp, rcond=None)[0]
    assert np.all(np.isfinite(red))
    np.testing.assert_allclose(red, want, rtol=1e-8, atol=1e-8 * np.abs(Jp).max())
