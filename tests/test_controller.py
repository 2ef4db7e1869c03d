"""The control law of Fig. 4 / eq. (21) for one sample, in both readings of the gains."""

import jax.numpy as jnp
import numpy as np
import pytest

from exdyn_jax.controller import (
    Controller,
    GainsError,
    control_torque,
    controller_model,
    damping_for_overshoot,
    nominal_machine,
    paper_gains,
    second_order_gains,
)
from exdyn_jax.dynamics import inverse_dynamics, mass_matrix
from exdyn_jax.machine import koivo1996

Q = jnp.array([0.3, -1.4, -0.9])
QD = jnp.array([0.2, -0.3, 0.5])
QDD = jnp.array([1.0, -0.5, 2.0])
LOAD_D = jnp.array([2.0e4, 5.0e3, 1.0e3])


def test_zero_error_gives_the_primary_controller(machine):
    nominal = nominal_machine(machine, 0.1)
    for space in ("acceleration", "torque"):
        g = paper_gains(space, kf=0.5)
        tau = control_torque(nominal, g, Q, QD, Q, QD, QDD, LOAD_D, LOAD_D)
        np.testing.assert_allclose(tau, inverse_dynamics(nominal, Q, QD, QDD) + LOAD_D, rtol=1e-12)


def test_error_terms_in_each_space(machine):
    nominal = nominal_machine(machine, 0.1)
    e = jnp.array([1e-3, -2e-3, 5e-4])
    ed = jnp.array([1e-2, 0.0, -1e-2])
    load = LOAD_D + jnp.array([100.0, -50.0, 10.0])
    g = paper_gains("torque", kf=0.7)
    tau = control_torque(nominal, g, Q - e, QD - ed, Q, QD, QDD, load, LOAD_D)
    want = inverse_dynamics(nominal, Q, QD, QDD) + LOAD_D + g.kp * e + g.kd * ed + 0.7 * (load - LOAD_D)
    np.testing.assert_allclose(tau, want, rtol=1e-10)
    g = paper_gains("acceleration", kf=0.7)
    q, qd = Q - e, QD - ed
    tau = control_torque(nominal, g, q, qd, Q, QD, QDD, load, LOAD_D)
    v = QDD + g.kd * ed + g.kp * e
    want = inverse_dynamics(nominal, q, qd, jnp.zeros(3)) + mass_matrix(nominal, q) @ v + LOAD_D + 0.7 * (load - LOAD_D)
    np.testing.assert_allclose(tau, want, rtol=1e-10)


def test_nominal_machine_offsets_masses_only(machine):
    nom = nominal_machine(machine, 0.1)
    np.testing.assert_allclose(nom.links.mass, 1.1 * np.asarray(machine.links.mass))
    np.testing.assert_array_equal(nom.links.inertia_zz, machine.links.inertia_zz)


def test_second_order_design_formulas(machine):
    assert damping_for_overshoot(0.10) == pytest.approx(0.5912, abs=1e-4)
    g = second_order_gains(0.10, 0.1)
    zeta = g.kd[0] / (2 * np.sqrt(g.kp[0]))
    assert zeta == pytest.approx(0.5912, abs=1e-4)
    assert zeta * np.sqrt(g.kp[0]) == pytest.approx(-np.log(0.02) / 0.1)
    gt = second_order_gains(0.10, 0.1, space="torque", machine=machine, q_operating=Q)
    np.testing.assert_allclose(gt.kp, g.kp * np.diag(np.asarray(mass_matrix(machine, Q))))


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: damping_for_overshoot(0.0), "overshoot"),
        (lambda: damping_for_overshoot(1.0), "overshoot"),
        (lambda: second_order_gains(0.1, 0.0), "settling"),
        (lambda: second_order_gains(0.1, 0.1, space="torque"), "operating pose"),
        (lambda: paper_gains("joint"), "space"),
    ],
)
def test_gain_errors(call, match):
    with pytest.raises(GainsError, match=match):
        call()


def test_controller_is_a_pytree_with_static_delay():
    import jax

    c = Controller(gains=paper_gains(), delay=True)
    leaves, tree = jax.tree_util.tree_flatten(c)
    assert len(leaves) == 9  # kp, kd, kf, mass_offset, inertia_offset, friction_scale, noise_q, noise_qd, noise_p (inner=None: no leaves)
    assert jax.tree_util.tree_unflatten(tree, leaves).delay is True


def test_controller_model_scales_masses_inertias_and_friction():
    """The controller's model: masses, centroidal inertias and friction each by its own factor."""
    machine = koivo1996()
    c = Controller(gains=paper_gains(), mass_offset=0.1, inertia_offset=0.2, friction_scale=0.5)
    model = controller_model(machine, c)
    for name in ("inertia_zz", "inertia_xx", "inertia_yy"):
        np.testing.assert_allclose(getattr(model.links, name), 1.2 * np.asarray(getattr(machine.links, name)))
    np.testing.assert_allclose(model.links.mass, 1.1 * np.asarray(machine.links.mass))
    np.testing.assert_allclose(model.friction.viscous, 0.5 * np.asarray(machine.friction.viscous))
    np.testing.assert_allclose(model.friction.coulomb, 0.5 * np.asarray(machine.friction.coulomb))
    np.testing.assert_allclose(model.friction.velocity_scale, machine.friction.velocity_scale)
    # the defaults: the paper's model, the plant's inertias and friction
    plain = controller_model(machine, Controller(gains=paper_gains()))
    np.testing.assert_allclose(plain.links.inertia_zz, machine.links.inertia_zz)
    np.testing.assert_allclose(plain.friction.coulomb, machine.friction.coulomb)
