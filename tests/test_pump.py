"""The pump's flow limit with flow sharing (docs/hydraulics.md, "Pump flow
sharing") and the drive's energy balance: the sharing factor, the reference
configuration untouched with sharing off, the pump shared by three open valves,
gradients with respect to the pump's flow, the machine file keys, and the
balance pump energy = work + losses + compression along spool-step runs."""

import dataclasses
import json
import warnings

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import tomli_w  # noqa: E402
from jax.test_util import check_grads  # noqa: E402

import exdyn_jax as ex  # noqa: E402
import exdyn_jax.plant as plant_module  # noqa: E402
from exdyn_jax.dynamics import friction_torques, kinetic_energy, potential_energy  # noqa: E402
from exdyn_jax.hydraulics import (  # noqa: E402
    FLOW_SHARING_WIDTH,
    DriveState,
    PowerTerms,
    chamber_volumes,
    drive_derivative,
    drive_power,
    end_stop_force,
    hydraulic_rollout,
    makeup_flow,
    orifice,
    ram_force,
    ram_parameters,
    relief_flow,
    rest_state,
    sharing_factor,
    spool_rate,
    supply_demand,
    supply_flows,
    supply_share,
)
from exdyn_jax.machine import MachineError, load_machine, machine_to_dict, save_machine, validate_machine  # noqa: E402
from exdyn_jax.plant import Plant, PlantState, configuration, plant_derivative  # noqa: E402
from exdyn_jax.rams import ram_lengths  # noqa: E402

Q0 = np.array([0.3, -1.6, -1.0])
POSE = np.array([0.0, -1.2, -0.5])  # mid-stroke: the boom lifts, the arm and bucket curl in against gravity
DT = 1e-3
W = FLOW_SHARING_WIDTH
#: the spool-step run of tests/test_hydraulics.py: (ram, start s, end s, command)
STEPS = ((0, 0.1, 0.6, 0.6), (0, 0.6, 1.1, -0.6), (1, 0.3, 0.9, -0.6), (1, 0.9, 1.5, 0.6),
         (2, 0.2, 0.7, 0.6), (2, 0.7, 1.3, -0.6))


@pytest.fixture(scope="module")
def machine():
    return ex.koivo1996()


def sharing(machine, on=True, **changes):
    return dataclasses.replace(machine, hydraulics=dataclasses.replace(machine.hydraulics, flow_sharing=on, **changes))


def spool_steps(n: int = 2000, scale: float = 1.0) -> np.ndarray:
    t = np.arange(n) * DT
    u = np.zeros((n, 3))
    for ram, a, b, value in STEPS:
        u[(t >= a - 1e-12) & (t < b - 1e-12), ram] = scale * value
    return u


def drive_of(traj) -> DriveState:
    return DriveState(traj.p_head, traj.p_rod, traj.spool)


def random_states(machine, n, seed=0):
    """``n`` drive states across the strokes, pressures from below tank to above the reliefs."""
    rng = np.random.default_rng(seed)
    for _ in range(n):
        lengths = tuple(rng.uniform(machine.rams.length_min, machine.rams.length_max))
        rates = tuple(rng.normal(0.0, 0.3, 3))
        drive = DriveState(tuple(rng.uniform(-1e6, 33e6, 3)), tuple(rng.uniform(-1e6, 33e6, 3)),
                           tuple(rng.uniform(-1.0, 1.0, 3)))
        yield lengths, rates, drive, tuple(rng.uniform(-1.2, 1.2, 3))


# ----------------------------------------------------------------------------- the sharing factor


def test_sharing_factor_is_a_smooth_min():
    """``s = min(1, Q_p / D)`` exactly outside the band ``Q_p (1 -+ w/2)``, within
    ``w/8`` of it inside, monotone, once differentiable, and 1 with zero slope at
    zero demand (no 0/0)."""
    qp = 3.5e-3
    d = np.linspace(-0.5, 3.0, 7001) * qp
    s = np.asarray(sharing_factor(d, qp))
    below, above = d <= (1 - W / 2) * qp, d >= (1 + W / 2) * qp
    assert np.all(s[below] == 1.0)
    np.testing.assert_allclose(s[above], qp / d[above], rtol=1e-15)
    delivered, ideal = s * d, np.minimum(d, qp)
    assert np.all(delivered <= ideal + 1e-15 * qp)
    assert np.all(ideal - delivered <= W / 8 * qp)
    np.testing.assert_allclose(np.max(ideal - delivered), W / 8 / (1 + W / 8) * qp, rtol=1e-6)  # at D = Q_p
    assert np.all(np.diff(s) <= 0) and np.all(s > 0)
    slope = jax.vmap(jax.grad(sharing_factor), in_axes=(0, None))
    for edge in ((1 - W / 2) * qp, (1 + W / 2) * qp):  # the slope is continuous across the band's edges
        lo, hi = slope(jnp.array([edge * (1 - 1e-9), edge * (1 + 1e-9)]), qp)
        assert abs(float(hi - lo)) < 1e-5 / qp
    g = jax.grad(sharing_factor, argnums=(0, 1))(0.0, qp)
    assert float(g[0]) == 0.0 and abs(float(g[1])) < 1e-12
    for at in (0.9, 1.0, 1.01, 2.0):  # inside the band and beyond it
        check_grads(sharing_factor, (at * qp, qp), order=2, modes=("fwd", "rev"), eps=1e-9 * qp)


# ----------------------------------------------------------------------------- the reference untouched


def _main_valve_flows(spool, p_head, p_rod, p):
    """The reference valve as main wrote it (before the pump's extension)."""
    up, um = jnp.maximum(spool, 0.0), jnp.maximum(-spool, 0.0)
    ps, pt, lam = p.supply_pressure, p.tank_pressure, p.laminar_drop
    q_h = p.valve_gain * (up * orifice(ps - p_head, lam) - um * orifice(p_head - pt, lam))
    q_r = p.valve_gain * (um * orifice(ps - p_rod, lam) - up * orifice(p_rod - pt, lam))
    return q_h, q_r


def _main_pressure_rates(length, rate, p_head, p_rod, spool, p):
    v_h, v_r = chamber_volumes(length, p)
    q_h, q_r = _main_valve_flows(spool, p_head, p_rod, p)
    leak = p.leakage * (p_head - p_rod)
    net_h = q_h - p.area_head * rate - leak - relief_flow(p_head, p) + makeup_flow(p_head, p)
    net_r = q_r + p.area_rod * rate + leak - relief_flow(p_rod, p) + makeup_flow(p_rod, p)
    return p.bulk_modulus / v_h * net_h, p.bulk_modulus / v_r * net_r


def _main_drive_derivative(machine, lengths, rates, drive, commands):
    """main's ``drive_derivative``: the rams one by one, an ideal supply."""
    forces, dp_h, dp_r, du = [], [], [], []
    for i in range(3):
        p = ram_parameters(machine, i)
        L, Ld = lengths[i], rates[i]
        ph, pr, u = drive.p_head[i], drive.p_rod[i], drive.spool[i]
        forces.append(ram_force(ph, pr, end_stop_force(L, Ld, p), p))
        rh, rr = _main_pressure_rates(L, Ld, ph, pr, u, p)
        dp_h.append(rh)
        dp_r.append(rr)
        du.append(spool_rate(u, commands[i], p))
    return tuple(forces), DriveState(tuple(dp_h), tuple(dp_r), tuple(du))


def test_sharing_off_is_the_reference_bit_for_bit(machine):
    """With ``flow_sharing`` off (the default) the drive is main's, whatever
    ``pump_flow`` is, and the pump's delivery is the ideal supply's."""
    assert machine.hydraulics.flow_sharing is False
    starved = sharing(machine, False, pump_flow=np.array(1e-6))
    for lengths, rates, drive, u in random_states(machine, 20):
        want = jax.tree_util.tree_leaves(_main_drive_derivative(machine, lengths, rates, drive, u))
        for m in (machine, starved):
            got = jax.tree_util.tree_leaves(drive_derivative(m, lengths, rates, drive, u))
            assert all(float(a) == float(b) for a, b in zip(got, want))
        assert supply_share(starved, drive) is None
        per_ram, total = supply_flows(starved, drive)
        demand = [supply_demand(drive.spool[i], drive.p_head[i], drive.p_rod[i], ram_parameters(machine, i))
                  for i in range(3)]
        np.testing.assert_allclose(per_ram, demand, rtol=1e-15, atol=1e-20)
        np.testing.assert_allclose(total, sum(demand), rtol=1e-14, atol=1e-19)


def test_rollout_with_sharing_off_is_mains(machine, monkeypatch):
    """The spool-step run of the reference configuration, bit for bit the same
    as with main's drive equations put back into the plant."""
    s0, u = rest_state(machine, Q0), spool_steps()
    new = jax.device_get(hydraulic_rollout(machine, s0, u, DT))
    monkeypatch.setattr(plant_module, "drive_derivative", _main_drive_derivative)
    old = jax.device_get(jax.jit(hydraulic_rollout.__wrapped__, static_argnames=("options",))(machine, s0, u, DT))
    for a, b in zip(new, old):
        np.testing.assert_array_equal(a, b)


def test_sharing_below_the_limit_is_the_reference(machine):
    """Spool steps of +-0.3 ask the pump for at most 161 L/min, inside the band's
    lower edge (204.75 L/min): the factor is exactly 1 and the run the reference's."""
    s0, u = rest_state(machine, Q0), spool_steps(scale=0.5)
    ref = jax.device_get(hydraulic_rollout(machine, s0, u, DT))
    _, total = supply_flows(machine, drive_of(ref))
    qp = float(machine.hydraulics.pump_flow)
    assert 0.7 * qp < float(np.max(total)) <= (1 - W / 2) * qp
    m = sharing(machine)
    shared = jax.device_get(hydraulic_rollout(m, rest_state(m, Q0), u, DT))
    assert np.all(np.asarray(supply_share(m, drive_of(shared))) == 1.0)
    for a, b in zip(shared, ref):
        np.testing.assert_allclose(a, b, rtol=1e-14, atol=0)


# ----------------------------------------------------------------------------- three valves open


def _speed_ratio(s, a):
    """Quasi-static speed with the meter-in flow scaled by ``s`` over the speed
    without, for a fed area ``A_in`` and a drained area ``A_out``, ``a = A_out / A_in``:
    ``sqrt((1 + a^3) / (1 / s^2 + a^3))`` (docs/hydraulics.md)."""
    return np.sqrt((1 + a**3) / (1 / s**2 + a**3))


def test_three_open_valves_share_the_pump(machine):
    """The boom raised, the arm and the bucket curled in, every valve fully
    open: the three ask for about 2.7 times the pump's flow. With sharing each
    meter-in flow is the same factor ``s`` times its demand, the pump delivers
    ``pump_flow`` exactly, and each ram slows by the quasi-static relation of
    that factor (``s`` itself for a meter-in governed ram)."""
    m = sharing(machine)
    qp = float(m.hydraulics.pump_flow)
    command = np.array([1.0, -1.0, -1.0])
    n = 1000
    u = np.tile(command, (n, 1))
    # at one state: the valves open, the rest pressures
    s0 = rest_state(m, POSE)
    drive = DriveState(s0.drive.p_head, s0.drive.p_rod, jnp.asarray(command))
    ideal, ideal_total = supply_flows(machine, drive)
    per_ram, total = supply_flows(m, drive)
    s = float(supply_share(m, drive))
    assert float(ideal_total) > 2.5 * qp
    np.testing.assert_allclose(total, qp, rtol=1e-14)
    np.testing.assert_allclose(s, qp / float(ideal_total), rtol=1e-14)
    np.testing.assert_allclose(per_ram, s * np.asarray(ideal), rtol=1e-14)
    # along a second of it
    ref = jax.device_get(hydraulic_rollout(machine, rest_state(machine, POSE), u, DT))
    run = jax.device_get(hydraulic_rollout(m, s0, u, DT))
    per_ram, total = (np.asarray(x) for x in supply_flows(m, drive_of(run)))
    s = np.asarray(supply_share(m, drive_of(run)))
    p = ram_parameters(m)
    demand = np.stack([supply_demand(run.spool[:, i], run.p_head[:, i], run.p_rod[:, i], ram_parameters(m, i))
                       for i in range(3)], axis=-1)
    late = demand.sum(axis=1) >= (1 + W / 2) * qp
    assert np.all(late[6:])  # the spools open in a few ms, then the pump is at its limit throughout
    np.testing.assert_allclose(total[late], qp, rtol=1e-13)
    np.testing.assert_allclose(per_ram, s * demand.T, rtol=1e-13, atol=1e-18)
    assert 0.4 < s[50:].min() and s[50:].max() < 0.55
    # the rams' strokes over the second, against the reference's
    stroke = [np.abs(np.asarray(ram_lengths(machine, t.q[-1])) - np.asarray(ram_lengths(machine, t.q[0])))
              for t in (ref, run)]
    ratio = stroke[1] / stroke[0]
    fed = np.where(command > 0, p.area_head, p.area_rod)
    drained = np.where(command > 0, p.area_rod, p.area_head)
    predicted = _speed_ratio(np.mean(s), drained / fed)
    np.testing.assert_allclose(ratio, predicted, rtol=0.05)
    assert ratio[0] < 1.15 * np.mean(s)  # the extending boom: close to s itself
    assert np.all(ratio > 0.45) and np.all(ratio < 0.9)
    # the pump's flow reaches the rams: the strokes' volume is the delivered volume less what the oil stored
    volume = float(np.sum(fed * stroke[1]))
    assert 0.9 * qp * n * DT < volume < qp * n * DT


def test_gradient_with_respect_to_the_pump_flow(machine):
    """Forward and reverse mode against central differences: the final ``q`` of
    80 ms with three valves fully open (the pump at its limit after 5 ms), as a
    function of a factor on ``pump_flow``."""
    m = sharing(machine)
    u = np.tile([1.0, -1.0, -1.0], (80, 1))
    q0 = jnp.asarray(POSE)

    def final_q(scale):
        mm = sharing(m, pump_flow=m.hydraulics.pump_flow * scale)
        return hydraulic_rollout(mm, rest_state(mm, q0), u, DT).q[-1]

    one = jnp.asarray(1.0)
    _, fwd = jax.jvp(final_q, (one,), (one,))
    q, pullback = jax.vjp(final_q, one)
    rev = np.array([float(pullback(row)[0]) for row in jnp.eye(3)])
    eps = 1e-4
    central = (np.asarray(final_q(one + eps)) - np.asarray(final_q(one - eps))) / (2 * eps)
    assert np.all(np.isfinite(fwd)) and np.all(np.abs(central) > 1e-4)  # a larger pump moves every ram further
    np.testing.assert_allclose(fwd, central, rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(rev, fwd, rtol=1e-10, atol=1e-14)
    # and the delivery itself, at the limit: one more m^3/s of pump is one more of delivery
    drive = DriveState(*(jnp.asarray(x) for x in (rest_state(m, q0).drive.p_head, rest_state(m, q0).drive.p_rod,
                                                   [1.0, -1.0, -1.0])))
    dq = jax.grad(lambda qp: supply_flows(sharing(m, pump_flow=qp), drive)[1])(m.hydraulics.pump_flow)
    np.testing.assert_allclose(dq, 1.0, rtol=1e-12)


# ----------------------------------------------------------------------------- machine files


def test_pump_keys_are_optional_in_machine_files(tmp_path, machine):
    """A ``[hydraulics]`` table without ``pump_flow`` and ``flow_sharing`` loads
    with the defaults and no warning; ``save_machine`` writes both and they
    round-trip, ``flow_sharing`` as a boolean."""
    data = machine_to_dict(machine)
    assert data["hydraulics"]["flow_sharing"] is False and data["hydraulics"]["pump_flow"] == 3.5e-3
    for key in ("pump_flow", "flow_sharing"):
        del data["hydraulics"][key]
    for fmt in ("toml", "json"):
        path = tmp_path / f"old.{fmt}"
        path.write_text(tomli_w.dumps(data) if fmt == "toml" else json.dumps(data))
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            m = load_machine(path)
        assert m.hydraulics.flow_sharing is False and float(m.hydraulics.pump_flow) == 3.5e-3
    changed = sharing(machine, pump_flow=np.array(2.5e-3))
    for suffix in (".toml", ".json"):
        path = save_machine(changed, tmp_path / f"pump{suffix}")
        text = path.read_text()
        assert ("flow_sharing = true" in text) if suffix == ".toml" else ('"flow_sharing": true' in text)
        back = load_machine(path)
        assert back.hydraulics.flow_sharing is True and float(back.hydraulics.pump_flow) == 2.5e-3
        assert jax.tree_util.tree_structure(back) == jax.tree_util.tree_structure(changed)


@pytest.mark.parametrize("key, value, fragment", [
    ("pump_flow", 0.0, "positive"),
    ("pump_flow", -1e-3, "positive"),
    ("pump_flow", float("nan"), "finite"),
    ("pump_flow", [1e-3, 1e-3, 1e-3], "shape"),
    ("pump_flow", "large", "not a number"),
    ("flow_sharing", "yes", "true or false"),
    ("flow_sharing", 1, "true or false"),
])
@pytest.mark.parametrize("fmt", ["toml", "json"])
def test_invalid_pump_keys_name_field_and_file(tmp_path, machine, key, value, fragment, fmt):
    data = machine_to_dict(machine)
    data["hydraulics"][key] = value
    path = tmp_path / f"bad.{fmt}"
    path.write_text(tomli_w.dumps(data) if fmt == "toml" else json.dumps(data))
    with pytest.raises(MachineError) as exc:
        load_machine(path)
    msg = str(exc.value)
    assert str(path) in msg and f"hydraulics.{key}" in msg and fragment in msg, msg


def test_validate_machine_checks_the_switch(machine):
    with pytest.raises(MachineError, match=r"^m\.toml: hydraulics\.flow_sharing: must be true or false"):
        validate_machine(sharing(machine, 1), source="m.toml")
    assert validate_machine(sharing(machine)) is not None


# ----------------------------------------------------------------------------- energy


def test_power_terms_sum_to_the_pump_power(machine):
    """At any state the pump's power is the sum of the other terms (an identity
    of the flow decomposition and the pressure equations), with leakage and
    with sharing on or off; and ``pump`` is ``p_s`` times :func:`supply_flows`."""
    leaky = dataclasses.replace(machine.hydraulics, leakage=np.array([1e-12, 2e-12, 3e-12]))
    for on in (False, True):
        m = sharing(dataclasses.replace(machine, hydraulics=leaky), on)
        states = list(random_states(m, 20, seed=1))
        terms = []
        for lengths, rates, drive, _ in states:
            t = drive_power(m, lengths, rates, drive)
            rest = sum(getattr(t, f) for f in PowerTerms._fields[1:])
            scale = sum(abs(float(getattr(t, f))) for f in PowerTerms._fields)
            assert abs(float(t.pump - rest)) < 1e-13 * scale
            np.testing.assert_allclose(t.pump, m.hydraulics.supply_pressure * supply_flows(m, drive)[1], rtol=1e-14)
            terms.append(t)
        # the same on (N, 3) arrays, a trajectory's layout
        lengths, rates = (np.array([x[k] for x in states]) for k in (0, 1))
        drive = DriveState(*(np.array([x[2][k] for x in states]) for k in range(3)))
        batch = drive_power(m, lengths, rates, drive)
        for f in PowerTerms._fields:
            np.testing.assert_allclose(getattr(batch, f), [getattr(t, f) for t in terms], rtol=1e-12, atol=1e-9)


def _three(x):
    return tuple(x[..., i] for i in range(3))


def _scalars(s0: PlantState) -> PlantState:
    """A ``rest_state`` with its ``(3,)`` arrays as 3-tuples of scalars, as the integrator carries it."""
    return PlantState(_three(s0.q), _three(s0.qd), s0.cut, DriveState(*(_three(x) for x in s0.drive)))


_QUADRATURES = PowerTerms._fields + ("friction", "end_stop", "volume_change")
_RK4 = jnp.array([[0.5, 1.0], [0.5, 2.0], [1.0, 2.0], [0.0, 1.0]])  # next stage's offset, weight in sixths


def _link_side_rates(machine, state):
    """What the energy balance integrates beside the drive's power terms, W:
    joint friction's dissipation ``qd . B``, the end stops' power on the links
    ``F_stop Ldot`` and the compression energy's volume term
    ``(p_h^2 A_h - p_r^2 A_r) Ldot / (2 beta)`` (from the states alone)."""
    at = configuration(machine, state.q)
    rates = tuple(at.levers[i] * state.qd[i] for i in range(3))
    friction = jnp.dot(friction_torques(machine, jnp.stack(state.qd)), jnp.stack(state.qd))
    stop, volume = 0.0, 0.0
    for i in range(3):
        p = ram_parameters(machine, i)
        stop = stop + end_stop_force(at.lengths[i], rates[i], p) * rates[i]
        ph, pr = state.drive.p_head[i], state.drive.p_rod[i]
        volume = volume + (ph * ph * p.area_head - pr * pr * p.area_rod) * rates[i] / (2 * p.bulk_modulus)
    return drive_power(machine, at.lengths, rates, state.drive), jnp.stack([friction, stop, volume])


@jax.jit
def _energy_run(machine, s0, u):
    """The plant with the power terms as quadrature states, in the rollout's RK4
    (four uniform steps per 1 ms sample, the stages in hydraulic_rollout's order)."""
    plant, h = Plant(machine), DT / 4
    x0 = (_scalars(s0), jnp.zeros(len(_QUADRATURES)))

    def f(x, command):
        terms, others = _link_side_rates(machine, x[0])
        return plant_derivative(plant, x[0], command), jnp.concatenate([jnp.stack(terms), others])

    def add(x, k, c):
        return jax.tree_util.tree_map(lambda a, b: a + c * b, x, k)

    def step(x, command):
        def stage(carry, c):
            trial, total = carry
            k = f(trial, command)
            return (add(x, k, c[0] * h), add(total, k, c[1] * h / 6)), None

        (_, total), _ = jax.lax.scan(stage, (x, x), _RK4)
        return total

    def sample(x, command):
        x, _ = jax.lax.scan(lambda y, _: (step(y, _three(command)), None), x, None, length=4)
        return x, x[0].q

    end, q = jax.lax.scan(sample, x0, u)
    return end, jnp.stack(q, axis=-1)


def _stored(machine, state):
    """``(T + V, sum V p^2 / (2 beta))``, J: the links' kinetic and potential
    energy and the oil's compression energy, from the state alone."""
    q, qd = jnp.stack(state.q), jnp.stack(state.qd)
    p = ram_parameters(machine)
    v_h, v_r = chamber_volumes(ram_lengths(machine, q), p)
    ph, pr = jnp.stack(state.drive.p_head), jnp.stack(state.drive.p_rod)
    oil = jnp.sum(v_h * ph * ph + v_r * pr * pr) / (2 * p.bulk_modulus)
    return kinetic_energy(machine, q, qd) + potential_energy(machine, q), oil


def energy_balance(machine, q0, u):
    """The run's energies, J: the quadratures, the links' work from the link side
    and the compression energy from the states; and the run's ``q``."""
    s0 = rest_state(machine, q0)
    end, q = jax.device_get(_energy_run(machine, s0, jnp.asarray(u)))
    e = dict(zip(_QUADRATURES, np.asarray(end[1])))
    (links0, oil0), (links1, oil1) = _stored(machine, _scalars(s0)), _stored(machine, end[0])
    e["work"] = float(links1 - links0) + e["friction"] - e["end_stop"]
    e["stored"] = float(oil1 - oil0) - e["volume_change"]
    return e, q


CASES = {  # machine changes, pose, commands
    "steps": ({}, Q0, spool_steps()),
    "steps-shared": ({"flow_sharing": True}, Q0, spool_steps()),
    "open-shared-leaky": ({"flow_sharing": True, "leakage": np.array([1e-12, 1e-12, 1e-12])}, Q0,
                          np.tile([1.0, 1.0, 1.0], (2000, 1))),
}


@pytest.fixture(scope="module")
def balances(machine):
    out = {}
    for name, (changes, q0, u) in CASES.items():
        m = dataclasses.replace(machine, hydraulics=dataclasses.replace(machine.hydraulics, **changes))
        out[name] = energy_balance(m, q0, u), m, q0, u
    return out


@pytest.mark.parametrize("case", CASES)
def test_energy_balance(balances, case):
    """Pump energy = throttling, relief, make-up and leakage losses + energy
    returned to the tank line + the pressures' work on the links (from the link
    side: kinetic and potential energy, joint friction, end stops) + the oil's
    compression energy (from the pressures and volumes), to 1e-6 of the pump's
    energy. The runs open the reliefs and the make-up valves, drive the bucket
    into its end stop, and hold the pump at its limit."""
    (e, q), m, q0, u = balances[case]
    losses = e["meter_in"] + e["meter_out"] + e["relief"] + e["makeup"] + e["leakage"] + e["tank"]
    residual = e["pump"] - (losses + e["work"] + e["stored"])
    assert abs(residual) < 1e-6 * e["pump"], residual / e["pump"]
    # each side on its own is the quadrature of its power term, to the integration's accuracy
    np.testing.assert_allclose(e["work"], e["mechanical"], rtol=1e-6, atol=1e-6 * e["pump"])
    np.testing.assert_allclose(e["stored"], e["compression"], rtol=1e-6, atol=1e-6 * e["pump"])
    # the quadrature ran along the rollout's own trajectory
    same_steps = ex.SimOptions.vmapped(substeps=4, spool_crossings=False)
    np.testing.assert_allclose(q, hydraulic_rollout(m, rest_state(m, q0), u, DT, options=same_steps).q[1:],
                               rtol=0, atol=1e-12)
    # and the balance is not carried by one term: every loss the run should have is there
    assert e["pump"] > 5e4 and e["meter_in"] > 0.2 * e["pump"] and e["meter_out"] > 1e3 and e["tank"] > 1e3
    assert abs(e["work"]) > 100.0 and e["friction"] > 100.0 and e["stored"] > 1e3 and e["makeup"] > 1.0
    if case.startswith("steps"):  # gravity and inertia drive rams against closed valves: the reliefs open
        assert e["relief"] > 500.0
    else:  # the bucket pushed into its cushion by the pump (supply below the reliefs' setting)
        assert e["end_stop"] < -100.0 and e["leakage"] > 100.0


def test_the_shared_pump_delivers_less(balances):
    """The same spool steps with the pump's flow limited: less pump energy, and
    the balance still closes (above)."""
    (full, _), *_ = balances["steps"]
    (shared, _), m, q0, u = balances["steps-shared"]
    _, total = supply_flows(m, drive_of(hydraulic_rollout(m, rest_state(m, q0), u, DT)))
    assert float(np.max(total)) <= float(m.hydraulics.pump_flow) * (1 + 1e-12)
    assert shared["pump"] < 0.97 * full["pump"]
