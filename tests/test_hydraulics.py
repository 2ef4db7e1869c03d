"""The hydraulic drive (docs/hydraulics.md): its pieces, the rest state, the
rollout's accuracy against an independent integration, the sealed drive's
natural frequencies, the end stops, the gradients, and that the force-driven
plant is untouched."""

import dataclasses

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import scipy.linalg  # noqa: E402
from jax.test_util import check_grads  # noqa: E402
from scipy.integrate import solve_ivp  # noqa: E402

import exdyn_jax as ex  # noqa: E402
from exdyn_jax.dynamics import forward_dynamics, mass_matrix  # noqa: E402
from exdyn_jax.hydraulics import (  # noqa: E402
    SUBSTEPS,
    DriveState,
    hydraulic_rollout,
    hydraulic_stiffness,
    orifice,
    ram_parameters,
    ramp,
    flowing_state,
    rest_state,
    spool_zero_crossings,
)
from exdyn_jax.integrator import step_lengths  # noqa: E402
from exdyn_jax.plant import Plant, PlantState, plant_derivative  # noqa: E402
from exdyn_jax.rams import ram_lengths, ram_lever_arms, ram_velocities  # noqa: E402

Q0 = np.array([0.3, -1.6, -1.0])
POSES = (Q0, np.array([0.0, -1.2, -0.5]), np.array([0.6, -2.0, 0.2]))
DT = 1e-3
#: (ram, start s, end s, spool command): steps of +-0.6 on each ram at different times
STEPS = ((0, 0.1, 0.6, 0.6), (0, 0.6, 1.1, -0.6), (1, 0.3, 0.9, -0.6), (1, 0.9, 1.5, 0.6),
         (2, 0.2, 0.7, 0.6), (2, 0.7, 1.3, -0.6))


@pytest.fixture(scope="module")
def machine():
    return ex.koivo1996()


def spool_steps(n: int = 2000) -> np.ndarray:
    t = np.arange(n) * DT
    u = np.zeros((n, 3))
    for ram, a, b, value in STEPS:
        u[(t >= a - 1e-12) & (t < b - 1e-12), ram] = value
    return u


def _flat(state: PlantState):
    return jnp.concatenate([jnp.ravel(jnp.asarray(x)) for x in jax.tree_util.tree_leaves(state)])


def _state(x) -> PlantState:
    return PlantState(x[0:3], x[3:6], x[6], DriveState(x[7:10], x[10:13], x[13:16]))


def _rhs(machine):
    """The JAX right-hand side on a flat state ``(q, qd, cut, p_head, p_rod, spool)``."""
    plant = Plant(machine)
    return lambda x, u: _flat(plant_derivative(plant, _state(x), u))


@pytest.fixture(scope="module")
def steps_run(machine):
    """The 2 s spool-step run at the default step and at half of it."""
    s0 = rest_state(machine, Q0)
    u = spool_steps()
    default = jax.device_get(hydraulic_rollout(machine, s0, u, DT))
    halved = jax.device_get(hydraulic_rollout(machine, s0, u, DT, options=ex.SimOptions.vmapped(substeps=2 * SUBSTEPS)))
    return u, default, halved


def mid_stroke_pose(machine):
    mid = 0.5 * (np.asarray(machine.rams.length_min) + np.asarray(machine.rams.length_max))
    q = jnp.asarray(Q0)
    for _ in range(20):  # each ram spans one joint: a diagonal Newton iteration
        q = q - (ram_lengths(machine, q) - mid) / ram_lever_arms(machine, q)
    np.testing.assert_allclose(ram_lengths(machine, q), mid, atol=1e-12)
    return q


# ----------------------------------------------------------------------------- the pieces


def test_orifice_law_turbulent_far_and_laminar_near_zero():
    lam = 0.2e6
    dp = np.array([-30e6, -10e6, -5e6, 5e6, 10e6, 30e6])
    f = np.asarray(orifice(dp, lam))
    np.testing.assert_allclose(f, np.sign(dp) * np.sqrt(np.abs(dp)), rtol=1e-3)  # |dp| >= 25 dp_lam
    small = np.array([-1e3, -10.0, 0.0, 10.0, 1e3])
    np.testing.assert_allclose(np.asarray(orifice(small, lam)), small / np.sqrt(lam), rtol=1e-4)
    slope = jax.grad(lambda x: orifice(x, lam))(0.0)
    np.testing.assert_allclose(slope, 1 / np.sqrt(lam), rtol=1e-14)
    assert np.all(np.diff(np.asarray(orifice(np.linspace(-1e7, 1e7, 2001), lam))) > 0)  # monotone


def test_ramp_is_exactly_zero_below_and_once_differentiable():
    d = 0.05e6
    x = np.array([-1e6, -1.0, -1e-9, 0.0])
    assert np.all(np.asarray(ramp(x, d)) == 0.0)
    grad = jax.vmap(jax.grad(lambda v: ramp(v, d)))
    assert np.all(np.asarray(grad(jnp.asarray(x))) == 0.0)
    np.testing.assert_allclose(ramp(np.array([0.25 * d, 0.5 * d, 2 * d]), d), [d / 32, d / 8, 1.5 * d], rtol=1e-15)
    # value and slope continuous at both joints (0 and d), the slope jumps in its derivative only
    for at in (0.0, d):
        eps = 1e-6 * d
        lo, hi = ramp(at - eps, d), ramp(at + eps, d)
        assert abs(float(hi - lo)) < 3 * eps
        s_lo, s_hi = grad(jnp.array([at - eps, at + eps]))
        assert abs(float(s_hi - s_lo)) < 1e-5
    np.testing.assert_allclose(grad(jnp.array([0.5 * d, 3 * d])), [0.5, 1.0], rtol=1e-14)


def test_spool_zero_crossings_are_where_the_spool_passes_zero(machine):
    """The held command's first-order spool passes zero at ``tau ln((u_c - u_0) / u_c)``."""
    tau = np.asarray(machine.hydraulics.spool_time_constant)
    period = 1e-3
    u0 = (0.02, -0.01, 0.3)
    cmd = (-0.8, 3.0, 0.5)  # the arm's command is clipped to 1 by the valve; the bucket does not reverse
    t = [float(x) for x in spool_zero_crossings(machine, u0, cmd, period)]
    for i in range(2):
        c = float(np.clip(cmd[i], -1, 1))
        assert 0.0 < t[i] < period
        assert abs(c + (u0[i] - c) * np.exp(-t[i] / tau[i])) < 1e-15
    assert t[2] == period
    far = spool_zero_crossings(machine, (0.5, 0.0, -0.2), (-0.5, 0.5, 0.0), period)
    assert [float(x) for x in far] == [period, period, period]  # too slow to reach zero; already at zero; command zero


def test_step_lengths_cover_the_period_and_end_on_the_breaks():
    h = step_lengths(1e-3, 4, (jnp.asarray(0.1e-3), jnp.asarray(1e-3), jnp.asarray(0.5e-3)))
    h = np.asarray(h)
    assert h.shape == (7,) and np.all(h >= 0)
    np.testing.assert_allclose(h.sum(), 1e-3, rtol=1e-15)
    ends = np.cumsum(h)
    for b in (0.1e-3, 0.25e-3, 0.5e-3, 0.75e-3):
        assert np.min(np.abs(ends - b)) < 1e-18
    assert np.sum(h == 0.0) == 2  # the break on a grid point, the one at the period's end


def test_steps_ending_at_spool_reversals_restore_the_order(machine):
    """Spools reversing every 25-30 ms: steps that straddle the valve's kink at
    ``u = 0`` lose RK4's order there; ending steps on the crossings (the
    default) cuts the error in ``q`` against a fine run by far more than a
    halved step would."""
    n = 600
    t = np.arange(n) * DT
    u = np.zeros((n, 3))
    u[:, 1] = 0.1 * np.sign(np.sin(2 * np.pi * t / 0.06 + 0.3))
    u[:, 2] = -0.08 * np.sign(np.sin(2 * np.pi * t / 0.05 + 1.0))
    s0 = rest_state(machine, Q0)

    def run(substeps, crossings):
        opts = ex.SimOptions.vmapped(substeps=substeps, spool_crossings=crossings)
        return jax.device_get(hydraulic_rollout(machine, s0, u, DT, options=opts))

    fine = run(32, True)
    dq, dp = {}, {}
    for c in (False, True):
        r = run(4, c)
        dq[c] = np.max(np.abs(r.q - fine.q))
        dp[c] = max(np.max(np.abs(r.p_head - fine.p_head) / fine.p_head), np.max(np.abs(r.p_rod - fine.p_rod) / fine.p_rod))
    assert dq[True] < 0.05 * dq[False] and dq[True] < 1e-9
    assert dp[True] < 0.3 * dp[False] and dp[True] < 1e-5
    assert np.ptp(fine.spool[:, 1]) > 0.15  # the spools did reverse


def test_ram_parameters_match_the_spec(machine):
    p = ram_parameters(machine)
    np.testing.assert_allclose(p.area_head, machine.rams.head_area, rtol=1e-15)
    np.testing.assert_allclose(p.area_rod, machine.rams.rod_area, rtol=1e-15)
    np.testing.assert_allclose(p.valve_gain, np.array([1.5e-3, 1.25e-3, 0.85e-3]) / np.sqrt(3.5e6), rtol=1e-15)
    np.testing.assert_allclose(p.relief_gain, np.array([1.5e-3, 1.25e-3, 0.85e-3]) / 1e6, rtol=1e-15)
    np.testing.assert_allclose(p.makeup_gain, np.array([1.5e-3, 1.25e-3, 0.85e-3]) / 0.5e6, rtol=1e-15)
    one = ram_parameters(machine, 2)
    np.testing.assert_allclose([one.area_head, one.valve_gain], [p.area_head[2], p.valve_gain[2]], rtol=1e-15)
    # orders of magnitude of the spec: the boom's k_h about 4e7 N/m at mid-stroke
    k = hydraulic_stiffness(machine, 0.5 * (machine.rams.length_min + machine.rams.length_max))
    assert 3.5e7 < float(k[0]) < 4.5e7


# ----------------------------------------------------------------------------- rest state


@pytest.mark.parametrize("pose", range(len(POSES)))
def test_rest_state_is_an_exact_equilibrium(machine, pose):
    q0 = POSES[pose]
    s0 = rest_state(machine, q0)
    L = np.asarray(ram_lengths(machine, q0))
    assert np.all(L > machine.rams.length_min) and np.all(L < machine.rams.length_max)
    p = ram_parameters(machine)
    ph, pr = np.asarray(s0.drive.p_head), np.asarray(s0.drive.p_rod)
    # the low-pressure chamber at tank pressure, both within tank .. relief
    assert np.all(np.minimum(ph, pr) == 0.5e6)
    assert np.all(np.maximum(ph, pr) < machine.rams.relief_pressure)
    f = ph * p.area_head - pr * p.area_rod
    np.testing.assert_allclose(f * ram_lever_arms(machine, q0), ex.gravity_torques(machine, q0), rtol=1e-13)
    d = plant_derivative(Plant(machine), s0, jnp.zeros(3))
    assert np.all(np.asarray(d.q) == 0) and float(d.cut) == 0
    for x in (*d.drive.p_head, *d.drive.p_rod, *d.drive.spool):  # every ramp and flow is exactly zero
        assert float(x) == 0.0
    # the accelerations vanish to rounding: joint torques ~1e5 N m over inertias ~1e4 kg m^2
    assert np.max(np.abs(np.asarray(d.qd))) < 1e-12
    # and it stays there: a rollout with closed valves does not move
    traj = hydraulic_rollout(machine, s0, np.zeros((50, 3)), DT)
    assert np.max(np.abs(np.asarray(traj.q) - q0)) < 1e-12
    np.testing.assert_allclose(traj.p_head[-1], ph, rtol=1e-12)


@pytest.mark.parametrize("direction", (1.0, -1.0))
def test_flowing_state_passes_the_flow_of_the_motion_at_the_asked_forces(machine, direction):
    """In steady flow the chambers' pressures hold still while the rams move
    and deliver the asked forces; the spools open in the direction of travel."""
    q0 = POSES[0]
    qd = direction * jnp.asarray([0.05, -0.1, 0.08])
    forces = ex.gravity_torques(machine, q0) / ram_lever_arms(machine, q0) + jnp.asarray([2e4, -1e4, 5e3])
    drive = flowing_state(machine, q0, qd, forces)
    p = ram_parameters(machine)
    np.testing.assert_allclose(np.asarray(drive.p_head) * p.area_head - np.asarray(drive.p_rod) * p.area_rod, forces, rtol=1e-10)
    state = PlantState(q0, qd, jnp.zeros(()), drive)
    d = plant_derivative(Plant(machine), state, jnp.asarray(drive.spool))
    for x in (*d.drive.p_head, *d.drive.p_rod):  # Pa/s, against pressures of 1e6-1e7 Pa
        assert abs(float(x)) < 1e-3
    assert np.all(np.sign(np.asarray(drive.spool)) == np.sign(np.asarray(ram_velocities(machine, q0, qd))))
    assert np.all(np.abs(np.asarray(drive.spool)) < 1)


# ----------------------------------------------------------------------------- accuracy


def _ivp(machine, x0, u, dt, method="DOP853"):
    """``method`` (DOP853, or the implicit Radau IIA with the exact Jacobian; rtol
    1e-10) on the same right-hand side, jitted. The commands are held (zero-order
    hold); an interval of samples with one command is one hold, integrated in one
    call with the samples as output times."""
    f = jax.jit(_rhs(machine))
    jac = jax.jit(jax.jacfwd(_rhs(machine)))
    extra = {"jac": lambda uj: (lambda t, y: np.asarray(jac(jnp.asarray(y), uj)))} if method == "Radau" else {}
    scale = np.concatenate([np.full(7, 1e-12), np.full(6, 1e-3), np.full(3, 1e-12)])  # pressures in Pa
    out = [np.asarray(x0)]
    x = np.asarray(x0)
    change = np.flatnonzero(np.any(np.diff(u, axis=0) != 0, axis=1)) + 1
    for a, b in zip(np.concatenate([[0], change]), np.concatenate([change, [len(u)]])):
        uj = jnp.asarray(u[a])
        t_eval = np.arange(1, b - a + 1) * dt
        sol = solve_ivp(lambda t, y: np.asarray(f(jnp.asarray(y), uj)), (0.0, (b - a) * dt), x, method=method,
                        rtol=1e-10, atol=scale, t_eval=t_eval, **{k: v(uj) for k, v in extra.items()})
        assert sol.success, sol.message
        out.extend(sol.y.T)
        x = sol.y[:, -1]
    return np.array(out)


def test_hydraulic_rollout_matches_solve_ivp(machine, steps_run):
    """2 s of spool steps of +-0.6 (the reliefs open, the make-up valves too) against DOP853."""
    u, traj, _ = steps_run
    s0 = rest_state(machine, Q0)
    ivp = _ivp(machine, _flat(s0), u, DT)
    assert traj.q.shape == (2001, 3) and traj.p_head.shape == (2001, 3) and traj.t.shape == (2001,)
    np.testing.assert_allclose(traj.t[-1], 2.0, rtol=1e-15)
    np.testing.assert_allclose(traj.q, ivp[:, 0:3], rtol=0, atol=1e-6)
    np.testing.assert_allclose(traj.p_head, ivp[:, 7:10], rtol=1e-4)
    np.testing.assert_allclose(traj.p_rod, ivp[:, 10:13], rtol=1e-4)
    np.testing.assert_allclose(traj.spool, ivp[:, 13:16], rtol=0, atol=1e-8)
    # the run exercises the whole drive: relief and make-up valves open, rams move
    p = ram_parameters(machine)
    assert max(traj.p_head.max(), traj.p_rod.max()) > float(p.relief_pressure)
    assert min(traj.p_head.min(), traj.p_rod.min()) < float(p.tank_pressure)
    assert min(traj.p_head.min(), traj.p_rod.min()) > -0.3e6  # no cavitation at these steps


@pytest.mark.slow
def test_hydraulic_rollout_matches_radau(machine, steps_run):
    """The same 2 s against an implicit integrator (Radau IIA, exact Jacobian), the
    kind made for stiff pressure states: 1e-6 rad and 1e-4 relative pressure."""
    u, traj, _ = steps_run
    ivp = _ivp(machine, _flat(rest_state(machine, Q0)), u, DT, method="Radau")
    np.testing.assert_allclose(traj.q, ivp[:, 0:3], rtol=0, atol=1e-6)
    np.testing.assert_allclose(traj.p_head, ivp[:, 7:10], rtol=1e-4)
    np.testing.assert_allclose(traj.p_rod, ivp[:, 10:13], rtol=1e-4)


def test_halving_the_step_changes_little(steps_run):
    _, traj, halved = steps_run
    np.testing.assert_allclose(traj.q, halved.q, rtol=0, atol=1e-6)
    np.testing.assert_allclose(traj.p_head, halved.p_head, rtol=1e-4)
    np.testing.assert_allclose(traj.p_rod, halved.p_rod, rtol=1e-4)
    assert np.ptp(traj.q[:, 2]) > 0.2  # the bucket moved


# ----------------------------------------------------------------------------- the sealed drive


def test_sealed_drive_natural_frequencies(machine):
    """The closed-valve drive linearised at a mid-stroke rest pose against
    ``det(K - w^2 D) = 0`` with ``K = Gamma diag(k_h) Gamma``; without joint
    friction the modes are undamped and their imaginary parts are the
    frequencies, with it ``|lambda|`` is."""
    q = mid_stroke_pose(machine)
    levers = np.diag(np.asarray(ram_lever_arms(machine, q)))
    K = levers @ np.diag(np.asarray(hydraulic_stiffness(machine, ram_lengths(machine, q)))) @ levers
    w = np.sqrt(scipy.linalg.eigh(K, np.asarray(mass_matrix(machine, q)), eigvals_only=True))
    f = w / (2 * np.pi)
    assert 2.5 < f[0] < 3.5 and 6 < f[1] < 8 and 25 < f[2] < 31  # the spec's 3 / 7 / 28 Hz
    frictionless = dataclasses.replace(machine, friction=dataclasses.replace(
        machine.friction, viscous=0 * machine.friction.viscous, coulomb=0 * machine.friction.coulomb))
    for m, part in ((frictionless, np.imag), (machine, np.abs)):
        s0 = rest_state(m, q)
        lam = np.linalg.eigvals(np.asarray(jax.jacfwd(lambda x: _rhs(m)(x, jnp.zeros(3)))(_flat(s0))))
        modes = lam[lam.imag > 1e-6]
        modes = modes[np.argsort(modes.imag)]
        assert modes.shape == (3,)
        np.testing.assert_allclose(part(modes), w, rtol=0.02)
    zeta = -modes.real / np.abs(modes)  # joint friction alone: about 0.05, 0.17, 0.37
    np.testing.assert_allclose(zeta, [0.05, 0.17, 0.37], atol=0.02)


def test_end_stops_hold_a_ram_at_its_stroke_end(machine):
    """The bucket ram driven into both ends with its spool open: it stops
    within a few millimetres of each, and stays there."""
    n = 2000
    for q0, command, end in ((Q0, 1.0, "max"), (POSES[2], -1.0, "min")):
        u = np.zeros((n, 3))
        u[:, 2] = command
        traj = jax.device_get(hydraulic_rollout(machine, rest_state(machine, q0), u, DT))
        L = np.asarray(jax.vmap(lambda qq: ram_lengths(machine, qq))(traj.q))[:, 2]
        if end == "max":
            beyond = L - float(machine.rams.length_max[2])
        else:
            beyond = float(machine.rams.length_min[2]) - L
        assert 0 < beyond[-1] < 3e-3  # it rests on the cushion, about F / k_e + d_e / 2 deep
        assert beyond.max() < 8e-3  # overshooting it by a few millimetres when it hits at full speed
        assert np.ptp(beyond[-200:]) < 1e-3  # and stays there (the machine still sways on it)
        assert np.all(np.isfinite(traj.p_head)) and np.all(np.isfinite(traj.p_rod))


# ----------------------------------------------------------------------------- the force model


def test_force_plant_is_the_paper_model(machine):
    """Without a drive the plant is the force-driven model: ``drive`` stays
    ``None`` and the accelerations are forward dynamics of ``Gamma F``; with
    one, the same dynamics with ``F = p_h A_h - p_r A_r`` (bit for bit)."""
    q, qd = jnp.asarray(Q0), jnp.array([0.1, -0.2, 0.3])
    p = ram_parameters(machine)
    ph, pr = jnp.array([12e6, 8e6, 5e6]), jnp.array([3e6, 6e6, 9e6])
    forces = ph * p.area_head - pr * p.area_rod
    plant = Plant(machine)
    d_force = plant_derivative(plant, PlantState(q, qd, jnp.zeros(())), forces)
    assert d_force.drive is None
    assert len(jax.tree_util.tree_leaves(PlantState(tuple(q), tuple(qd), jnp.zeros(())))) == 7  # as rk4 stacks it
    want = forward_dynamics(machine, q, qd, ram_lever_arms(machine, q) * forces)
    np.testing.assert_allclose(jnp.stack(d_force.qd), want, rtol=1e-12)
    drive = DriveState(tuple(ph), tuple(pr), (0.0, 0.0, 0.0))
    d_hyd = plant_derivative(plant, PlantState(tuple(q), tuple(qd), jnp.zeros(()), drive), jnp.zeros(3))
    for a, b in zip(d_hyd.qd, d_force.qd):
        assert float(a) == float(b)


# ----------------------------------------------------------------------------- gradients


@pytest.mark.slow
def test_gradients_of_a_short_rollout(machine):
    """Forward and reverse mode against finite differences: the final ``q`` of
    60 ms of spool steps with respect to the bulk modulus, the valves' rated
    flows and the dead volumes (as factors on their defaults)."""
    h = machine.hydraulics
    u = np.zeros((60, 3))
    u[5:, 0], u[10:, 1], u[:, 2] = 0.6, -0.6, 0.6
    q0 = jnp.asarray(POSES[1])

    def final_q(scales):
        hy = dataclasses.replace(h, bulk_modulus=h.bulk_modulus * scales[0],
                                 valve_rated_flow=h.valve_rated_flow * scales[1:4],
                                 dead_volume_head=h.dead_volume_head * scales[4],
                                 dead_volume_rod=h.dead_volume_rod * scales[5])
        m = dataclasses.replace(machine, hydraulics=hy)
        return hydraulic_rollout(m, rest_state(m, q0), u, DT).q[-1]

    scales = jnp.ones(6)
    g = jax.jacfwd(final_q)(scales)
    assert np.all(np.abs(np.asarray(g)).max(axis=0) > 1e-6)  # every parameter matters
    check_grads(final_q, (scales,), order=1, modes=("fwd", "rev"), atol=1e-8, rtol=1e-5)


def test_a_relief_passes_the_displaced_flow_at_a_stall(machine):
    """With the port reliefs set below the boom's holding pressure and the valves
    closed, the boom sinks on its head-side relief: once the creep is steady
    the relief passes what the ram displaces, K_rel s(p_h - p_relief) = A_h |Ldot|,
    as the relief's law says (the oil's compression the only other term)."""
    q0 = np.array([0.3, -1.6, -1.0])
    p_hold = float(np.asarray(rest_state(machine, q0).drive.p_head)[0])
    low = dataclasses.replace(machine, rams=dataclasses.replace(machine.rams, relief_pressure=0.6 * p_hold))
    s0 = rest_state(machine, q0)  # the pressures that held the boom before the relief was lowered
    traj = hydraulic_rollout(low, s0, np.zeros((800, 3)), DT)
    p = ram_parameters(low, 0)
    k = -1  # the last sample: the creep has settled
    q, qd = traj.q[k], traj.qd[k]
    rate = float(ram_lever_arms(low, q)[0] * qd[0])
    assert rate < -1e-3  # the boom sinks
    relief = float(p.relief_gain * ramp(traj.p_head[k, 0] - p.relief_pressure, p.ramp_smoothing))
    displaced = float(p.area_head) * abs(rate)
    assert abs(relief - displaced) < 0.01 * displaced
    # what remains is the oil's compression, V_h / beta dp_h/dt (dp_h/dt from the samples)
    v_h = float(p.dead_volume_head + p.area_head * (ram_lengths(low, q)[0] - p.length_min))
    dp_dt = float(traj.p_head[k, 0] - traj.p_head[k - 2, 0]) / (2 * DT)
    np.testing.assert_allclose(relief + v_h / float(p.bulk_modulus) * dp_dt, displaced, rtol=2e-4)
    assert float(traj.p_head[k, 0]) > float(p.relief_pressure)  # held above its setting by the flow
