"""The simulator core: one public ``step``, its options, and the loops built on it."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)

from exdyn_jax import Plant, PlantState, SimOptions, SimResult, State, StepInputs, simulate, step  # noqa: E402
from exdyn_jax.controller import nominal_machine  # noqa: E402
from exdyn_jax.reference import Reference  # noqa: E402
from exdyn_jax.scenario import paper_scenario, plan_reference  # noqa: E402
from exdyn_jax.simulation import desired_load  # noqa: E402


@pytest.fixture(scope="module")
def dig():
    """0.3 s of the paper's dig from t = 1.0 s, where the edge enters the soil."""
    scen = paper_scenario()
    ref = plan_reference(scen)
    short = Reference(*[jnp.asarray(f[1000:1301]) for f in ref])
    return scen, short


def _hand_loop(scen, ref, options):
    """The closed loop written by a user: a scan over ``step``."""
    plant = Plant(scen.machine, scen.soil, scen.contact)
    ctrl = scen.controller
    _, load = desired_load(scen.soil, scen.contact, nominal_machine(scen.machine, ctrl.mass_offset), ref)
    three = lambda a: (a[0], a[1], a[2])  # noqa: E731
    period = ref.t[1] - ref.t[0]

    def body(state, xs):
        k, q_d, qd_d, qdd_d, tip_d, load_d = xs
        inputs = StepInputs(k, three(q_d), three(qd_d), three(qdd_d), (tip_d[0], tip_d[1]), three(load_d), three(load_d))
        new, sig = step(plant, ctrl, state, inputs, period, options)
        return new, jnp.stack(sig.q)

    q0, qd0 = ref.q[0], ref.qd[0]
    state0 = State(PlantState(three(q0), three(qd0), jnp.zeros(())))
    xs = (jnp.arange(ref.t.shape[0], dtype=jnp.int32), ref.q, ref.qd, ref.qdd, ref.cartesian[:, :2], load)
    _, q = jax.jit(lambda s, x: jax.lax.scan(body, s, x))(state0, xs)
    return np.asarray(q)


def test_a_scan_over_step_is_simulate(dig):
    """``simulate`` is a scan over the public ``step``: the same angles to rounding
    for a user's own loop, in the scanned and the written-out RK4 layouts."""
    scen, ref = dig
    want = np.asarray(simulate(scen.machine, scen.soil, scen.contact, scen.controller, ref).q)
    for options in (SimOptions.vmapped(), SimOptions.vmapped(stages="unrolled")):
        got = _hand_loop(scen, ref, options)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-10)
    assert np.ptp(want[:, 0]) > 1e-3  # the joints moved


def test_every_layout_gives_the_same_dig(dig):
    """The layouts change the compiled program, not the results: the presets and
    each single switch agree with the default to rounding, flags exactly; with
    sensor noise and a one-sample delay (the measured-state carry) too."""
    scen, ref = dig
    noisy = dataclasses.replace(scen.controller, noise_q=jnp.float64(1e-4), noise_qd=jnp.float64(1e-3), delay=True)
    layouts = [
        SimOptions.vmapped(),
        SimOptions.batch(),
        SimOptions(chunk=1),
        SimOptions(flat_carry=False),
        SimOptions(stages="unrolled"),
        SimOptions.vmapped(fusion_barriers="full"),
    ]
    for ctrl, key in ((scen.controller, None), (noisy, jax.random.PRNGKey(1))):
        args = (scen.machine, scen.soil, scen.contact, ctrl, ref)
        base = simulate(*args, key=key)
        for options in layouts:
            got = simulate(*args, key=key, options=options)
            # the noisy, delayed loop saturates its rams on and off, and a last-bit
            # difference of the solves can flip a clip: there the state is compared,
            # to 1e-6 of its scale, far above the differences seen
            fields = SimResult._fields if key is None else ("q", "qd", "cut")
            tol = 1e-9 if key is None else 1e-6
            for name in fields:
                x, y = getattr(base, name), getattr(got, name)
                if name == "summary" and key is None:
                    x, y = jax.tree_util.tree_leaves(x), jax.tree_util.tree_leaves(y)
                for xx, yy in zip(jax.tree_util.tree_leaves(x), jax.tree_util.tree_leaves(y)):
                    xx, yy = np.asarray(xx), np.asarray(yy)
                    if np.issubdtype(xx.dtype, np.floating):
                        scale = np.max(np.abs(xx[np.isfinite(xx)])) if np.any(np.isfinite(xx)) else 1.0
                        np.testing.assert_allclose(yy, xx, rtol=0, atol=tol * scale + 1e-15, err_msg=f"{name} {options}")
                    else:
                        np.testing.assert_array_equal(yy, xx, err_msg=f"{name} {options}")


@pytest.mark.parametrize(
    "changes, message",
    [
        (dict(stages="rk45"), "SimOptions.stages must be one of scan, unrolled"),
        (dict(solve="lu"), "SimOptions.solve"),
        (dict(substeps=0), "SimOptions.substeps must be a positive integer"),
        (dict(substeps=2.0), "SimOptions.substeps must be a positive integer"),
        (dict(chunk=0), "SimOptions.chunk must be None or a positive integer"),
        (dict(fusion_barriers=True), "SimOptions.fusion_barriers must be one of off, kinematics, full"),
        (dict(fusion_barriers="kinematics"), "packed constants are the single-trajectory layout"),
    ],
)
def test_bad_options_are_named(changes, message):
    with pytest.raises(ValueError, match=message):
        SimOptions(**changes)


def test_options_are_static_and_hashable():
    """Options are part of the jit cache key: equal options hash alike."""
    assert hash(SimOptions.batch()) == hash(SimOptions.batch())
    assert SimOptions.batch(substeps=2) != SimOptions.batch()
    assert SimOptions().replace(substeps=3).substeps == 3
