"""The Scenario pytree and vary(): batches by tree path (float64, conftest.py).

``vary`` puts per-sample values at named leaves and marks them in an axes tree;
simulate_varied then runs the batch through simulate_batch. The batches here
are checked against a loop of simulate over the samples, each built on its own
from the same values, on short digs (0.2 s) in free air and in soil.
"""

import dataclasses

import jax
import numpy as np
import pytest

import exdyn_jax
from exdyn_jax import replace
from exdyn_jax.scenario import Scenario, paper_scenario, plan_reference
from exdyn_jax.sim_options import SimOptions
from exdyn_jax.simulation import simulate
from exdyn_jax.soil_classes import soil_preset
from exdyn_jax.variation import VaryError, batch_arguments, batch_size, leaf_paths, scale, simulate_varied, vary

DURATION = 0.2


@pytest.fixture(scope="module")
def base():
    return replace(paper_scenario("paper-acceleration"), duration=DURATION)


def _axes_at(axes):
    """The dotted paths whose axis is 0."""
    out = []

    def walk(node, prefix):
        if dataclasses.is_dataclass(node):
            for f in dataclasses.fields(node):
                if not f.metadata.get("static", False):
                    walk(getattr(node, f.name), f"{prefix}.{f.name}" if prefix else f.name)
        elif node == 0:
            out.append(prefix)

    walk(axes, "")
    return sorted(out)


def _sample(batched, axes, i):
    """Sample ``i`` of a varied scenario, as one plain scenario."""
    return jax.tree_util.tree_map(lambda a, x: x if a is None else x[i], axes, batched, is_leaf=lambda x: x is None)


def test_scenario_is_a_pytree(base):
    leaves, tree = jax.tree_util.tree_flatten(base)
    again = jax.tree_util.tree_unflatten(tree, leaves)
    assert again.rate == base.rate and again.duration == DURATION and again.substeps == 1
    assert base.steps == round(DURATION * base.rate) + 1
    # static options are part of the structure, not leaves
    assert jax.tree_util.tree_structure(replace(base, rate=500.0)) != tree
    out = jax.jit(lambda s: s.controller.gains.kp * s.rate)(base)
    np.testing.assert_allclose(out, np.asarray(base.controller.gains.kp) * 1000.0)


def test_vary_builds_the_values_and_the_axes(base):
    kp = np.asarray(base.controller.gains.kp)
    masses = np.asarray(base.machine.links.mass)
    batched, axes = vary(base, {
        "soil.k_s": np.array([1e5, 2e5, 3e5]),
        "controller.gains.kp": vary.scale(np.array([1.0, 2.0, 0.5])),
        "controller.gains.kf": np.array([0.0, 0.5, 1.0]),
        "machine.links.mass": masses * np.array([[1.0], [1.1], [0.9]]),
        "contact.ground_height": np.array([-1.5, -1.4, -1.6]),
        "controller.mass_offset": np.array([0.0, 0.1, 0.2]),
    })
    assert _axes_at(axes) == sorted(["soil.k_s", "controller.gains.kp", "controller.gains.kf", "machine.links.mass",
                                     "contact.ground_height", "controller.mass_offset"])
    assert isinstance(batched, Scenario) and isinstance(axes, Scenario)
    assert batch_size(batched, axes) == 3
    np.testing.assert_array_equal(batched.soil.k_s, [1e5, 2e5, 3e5])
    np.testing.assert_array_equal(batched.controller.gains.kp, kp * np.array([[1.0], [2.0], [0.5]]))
    np.testing.assert_array_equal(batched.controller.gains.kf, np.repeat([[0.0], [0.5], [1.0]], 3, axis=1))
    assert batched.machine.links.mass.shape == (3, 3)
    # the unvaried leaves are the base's own objects, unbatched
    assert batched.soil.eps is base.soil.eps and batched.plan is base.plan
    assert batched.controller.gains.kd is base.controller.gains.kd
    # the axes lay out as simulate_batch's in_axes
    args, in_axes = batch_arguments(batched, axes)
    assert len(args) == len(in_axes) == 5 and in_axes[4] is None
    assert in_axes[1].k_s == 0 and in_axes[1].eps is None and in_axes[2].ground_height == 0
    # and serve vmap directly
    out = jax.vmap(lambda s: s.controller.gains.kp * s.controller.mass_offset, in_axes=(axes,))(batched)
    np.testing.assert_allclose(out, kp * np.array([[1.0], [2.0], [0.5]]) * np.array([[0.0], [0.1], [0.2]]))


def test_scale_and_the_function_attribute_agree(base):
    f = np.array([1.0, 3.0])
    a, _ = vary(base, {"controller.gains.kd": scale(f)})
    b, _ = vary(base, {"controller.gains.kd": vary.scale(f)})
    c, _ = vary(base, {"controller.gains.kd": scale(np.outer(f, np.ones(3)))})
    np.testing.assert_array_equal(a.controller.gains.kd, b.controller.gains.kd)
    np.testing.assert_array_equal(a.controller.gains.kd, c.controller.gains.kd)


def test_leaf_paths_finds_every_member():
    mixed = soil_preset("silty_clay", "mixed", weights=np.array([1.0, 0.0, 0.0]))
    assert leaf_paths(mixed, "h", "soil") == ["soil.alekseeva.h", "soil.fee.h", "soil.zelenin.h"]
    assert leaf_paths(mixed, "phi", "soil") == ["soil.fee.phi"]
    assert leaf_paths(soil_preset("silty_clay"), "phi", "soil") == []
    assert leaf_paths(None, "h", "soil") == []


@pytest.mark.parametrize("changes, message", [
    ({"soil.phii": np.ones(2)}, "'soil.phii'.*no field 'phii'"),
    ({"soil.kss": np.ones(2)}, "did you mean 'k_s'"),
    ({"rate": np.ones(2)}, "'rate'.*static field"),
    ({"controller.gains.space": np.ones(2)}, "'controller.gains.space'.*static field"),
    ({"machine.links": np.ones(2)}, "'machine.links' names a subtree"),
    ({"soil.k_s.x": np.ones(2)}, "'soil.k_s.x'.*is a leaf"),
    ({"soil.k_s": 1.0}, "'soil.k_s'.*leading batch axis"),
    ({"controller.gains.kp": np.ones((2, 4))}, r"'controller.gains.kp'.*shape \(2, 4\).*\(3,\)"),
    ({"soil.k_s": np.ones((2, 3))}, r"'soil.k_s'.*give \(2,\)"),
    ({"soil.k_s": np.ones(2), "soil.eps": np.ones(3)}, "disagree.*'soil.k_s' has 2.*'soil.eps' has 3"),
    ({"controller_soil.k_s": np.ones(2)}, "'controller_soil.k_s'.*shared"),
    ({"plan.durations": np.ones((2, 5))}, "'plan.durations'.*durations"),
    ({"": np.ones(2)}, "dotted string"),
])
def test_bad_paths_are_named(base, changes, message):
    with pytest.raises(VaryError, match=message):
        vary(replace(base, controller_soil=base.soil), changes)


def test_free_air_soil_is_none(base):
    with pytest.raises(VaryError, match="'soil.k_s'.*Scenario.soil is None"):
        vary(replace(base, soil=None), {"soil.k_s": np.ones(2)})
    with pytest.raises(VaryError, match="explicit path"):
        vary(replace(base, path=base.reference_path()), {"plan.cut_depth": np.ones(2)})


def _loop(batched, axes, n, per_sample_plan=False):
    run = simulate
    out = []
    for i in range(n):
        s = _sample(batched, axes, i)
        ref = plan_reference(s) if per_sample_plan else plan_reference(batched)
        out.append(run(s.machine, s.soil, s.contact, s.controller, ref, nominal_soil=s.controller_soil,
                       options=SimOptions(substeps=s.substeps), record=False).summary)
    return out


def _assert_same(got, want, i):
    for name in ("mse", "energy", "fill", "peak_ram_force", "saturation_time", "max_tip_error"):
        np.testing.assert_allclose(np.asarray(getattr(got, name))[i], np.asarray(getattr(want, name)),
                                   rtol=1e-9, atol=1e-15, err_msg=name)
    assert bool(np.asarray(got.diverged)[i]) == bool(want.diverged)


def test_batch_equals_a_loop_in_free_air(base):
    free = replace(base, soil=None)
    batched, axes = vary(free, {
        "controller.gains.kp": scale(np.array([1.0, 0.7])),
        "machine.links.mass": np.asarray(free.machine.links.mass) * np.array([[1.0], [1.05]]),
        "controller.mass_offset": np.array([0.1, 0.0]),
    })
    assert batch_size(batched, axes) == 2
    got = simulate_varied(batched, axes, options=SimOptions.batch(fusion_barriers="off"))
    assert got.mse.shape == (2,)
    for i, want in enumerate(_loop(batched, axes, 2)):
        _assert_same(got, want, i)
    assert not np.isclose(got.mse[0], got.mse[1], rtol=1e-3, atol=0.0)


def test_batch_equals_a_loop_in_soil_with_per_sample_plans(base):
    # the ground line above the starting edge: the bucket is in the soil from the start
    soil = replace(base, contact=replace(base.contact, ground_height=np.float64(-0.3)), controller_soil=base.soil)
    batched, axes = vary(soil, {
        "soil.k_s": np.asarray(base.soil.k_s) * np.array([1.0, 3.0]),
        "plan.cut_depth": np.array([0.5, 0.4]),
        "soil.h": np.array([0.5, 0.4]),
    })
    got = simulate_varied(batched, axes, options=SimOptions.batch(fusion_barriers="off"))
    assert not np.any(got.reference_outside)
    for i, want in enumerate(_loop(batched, axes, 2, per_sample_plan=True)):
        _assert_same(got, want, i)
    assert got.energy[1] > got.energy[0]


def test_a_varied_drive_runs_on_the_drive(base):
    """A scenario with ``actuator="hydraulic"`` varied in its drive's parameters
    runs on the hydraulic plant, each sample as its own simulate."""
    from exdyn_jax.hydraulics import SUBSTEPS

    drive = replace(base, soil=None, actuator="hydraulic", substeps=SUBSTEPS)
    h = drive.machine.hydraulics
    batched, axes = vary(drive, {"machine.hydraulics.bulk_modulus": float(h.bulk_modulus) * np.array([0.5, 1.5])})
    got = simulate_varied(batched, axes)
    assert got.drive is not None and got.drive.peak_p_head.shape == (2, 3)
    for i in range(2):
        one = _sample(batched, axes, i)
        want = simulate(one.machine, None, one.contact, one.controller, plan_reference(one), actuator="hydraulic",
                        record=False).summary
        np.testing.assert_allclose(got.mse[i], want.mse, rtol=1e-9)
        np.testing.assert_allclose(got.drive.peak_p_head[i], want.drive.peak_p_head, rtol=1e-9)
    assert got.drive.peak_p_head[0, 0] != got.drive.peak_p_head[1, 0]


def test_gradient_through_the_scenario_matches_finite_differences(base):
    """d mse / d phi of an FEE soil, through jax.grad of a function of the whole Scenario."""
    fee = soil_preset("silty_clay", "fee")
    s0 = replace(base, soil=fee, contact=replace(base.contact, ground_height=np.float64(-0.3)), duration=0.05)
    ref = plan_reference(s0)

    def mse(s):
        return simulate(s.machine, s.soil, s.contact, s.controller, ref, record=False).summary.mse

    grad = jax.jit(jax.grad(mse))(s0)
    assert isinstance(grad, Scenario)
    phi = float(fee.phi)
    h = 1e-6
    f = jax.jit(lambda p: mse(replace(s0, soil=replace(fee, phi=p))))
    fd = (f(phi + h) - f(phi - h)) / (2 * h)
    assert float(grad.soil.phi) != 0.0
    np.testing.assert_allclose(float(grad.soil.phi), float(fd), rtol=1e-4)


def test_public_exports():
    assert exdyn_jax.vary is vary
    assert exdyn_jax.Scenario is Scenario
    assert exdyn_jax.simulate_varied is simulate_varied
