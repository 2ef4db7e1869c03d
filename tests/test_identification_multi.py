"""One machine, several digs: per-dig soil, stacked logs and held-out prediction error.

Exact synthetic digs as in tests/test_identification_ls.py (the paper's
closed-loop dig with one perturbed machine, recorded forces replayed open
loop, ``qdd`` from ``forward_dynamics``), now in different soils, slices and
ground lines:

* A: soil 1 (k_s 30 kPa, mu N 800 N, eps 40 kN/m^3), h = 0.5 m, ground -1.5 m;
* B: soil 2 (k_s 60 kPa, mu N 900 N, eps 25 kN/m^3), h = 0.3 m, ground -1.6 m;
* C: soil 1, h = 0.3 m, ground -1.5 m;
* D (held out): soil 1, h = 0.4 m, at the full 1 kHz, the 602 samples from
  1.5 s (in the drag).

Only the first 3 s of the paper's 5 s plan are simulated (approach and drag).
A, B, C are fitted at 100 Hz (301 samples each). All share one compiled
``simulate``; the held-out dig has as many samples as the A + C stack, so that
it reuses that shape's compiled regressor (compilation dominates here).
"""

import dataclasses
import json

import jax
import numpy as np
import pytest
from test_identification_ls import record_dig, sub

from exdyn_jax import scenario as sc
from exdyn_jax.kinematics import tip_position
from identification import equation_error as E
from identification import regressor as R
from identification.data import DigLog, Smoothing
from identification.holdout import (
    fitted_parameters,
    holdout_split,
    prediction_error,
    stack_logs,
)
from identification.least_squares import (
    check_soil_groups,
    fit_least_squares,
    grouped_parameter_names,
    grouped_parameter_vector,
    joint_torques,
    predict_torques,
)

f64 = np.float64


@pytest.fixture(scope="module")
def scen():
    return sc.paper_scenario()


@pytest.fixture(scope="module")
def soils(scen):
    one = dataclasses.replace(scen.soil, k_s=f64(30e3), eps=f64(40e3), mu=f64(0.4), N=f64(2000.0))
    two = dataclasses.replace(scen.soil, k_s=f64(60e3), eps=f64(25e3), mu=f64(0.3), N=f64(3000.0))
    return {
        "A": dataclasses.replace(one, h=f64(0.5)),
        "B": dataclasses.replace(two, h=f64(0.3)),
        "C": dataclasses.replace(one, h=f64(0.3)),
        "D": dataclasses.replace(one, h=f64(0.4)),
    }


GROUND = {"A": -1.5, "B": -1.6, "C": -1.5, "D": -1.5}


def as_log(data, machine, contact):
    """A DigLog of exact samples (smoothing bypassed: q is the measurement)."""
    tip = np.asarray(jax.vmap(lambda qq: tip_position(machine, qq))(data["q"]))
    dt = float(data["t"][1] - data["t"][0])
    gh = float(contact.ground_height)
    return DigLog(
        t=data["t"], q=data["q"], qd=data["qd"], qdd=data["qdd"], ram_force=data["F"], f_tip=None,
        q_measured=data["q"], qd_measured=None, ram_length=None, tip=tip, engaged=tip[:, 1] < gh,
        cut_length=data["cut"], ground_height=gh, sample_rate=1.0 / dt, source=None, smoothing=Smoothing(),
        machine=machine, machine_ref="koivo1996", angle_source="angles", force_source="forces", contact=contact,
    )


@pytest.fixture(scope="module")
def logs(true_machine, nominal, soils, scen):
    ref = sc.plan_reference(scen)
    ref = type(ref)(*(np.asarray(x)[:3001] for x in ref))  # 0-3 s: approach and drag
    out = {}
    for name, soil in soils.items():
        contact = dataclasses.replace(scen.contact, ground_height=f64(GROUND[name]))
        data = record_dig(true_machine, soil, contact, scen, ref)
        if name == "D":
            data = {k: v[1500:2102] for k, v in data.items()}
        else:
            data = sub(data, 10)
        out[name] = as_log(data, nominal, contact)
    return out


@pytest.fixture(scope="module")
def per_dig(logs, soils):
    """A, B, C stacked, one soil per log."""
    return stack_logs([logs[k] for k in "ABC"], soil=[soils[k] for k in "ABC"])


@pytest.fixture(scope="module")
def ls_per_dig(per_dig, nominal):
    return fit_least_squares(nominal, *per_dig.fit_arguments(), **per_dig.fit_options())


@pytest.fixture(scope="module")
def ee_per_dig(per_dig, nominal):
    return E.fit_equation_error(nominal, *per_dig.fit_arguments(), **per_dig.fit_options())


def combined(soil):
    """The two combinations one slice identifies: k_p k_s + k_p mu N / (b h), k_p eps."""
    bh = float(soil.b * soil.h)
    return float(soil.k_p * soil.k_s + soil.k_p * soil.mu * soil.N / bh), float(soil.k_p * soil.eps)


# ----------------------------------------------------------------------------- stacking


@pytest.mark.slow
def test_stack_logs_keeps_each_logs_ground_and_slice(logs, soils, per_dig):
    a, b, c = (logs[k] for k in "ABC")
    n = len(a) + len(b) + len(c)
    assert per_dig.q.shape == (n, 3) and per_dig.cut_length.shape == (n,)
    assert np.all(np.diff(per_dig.t) > 0)
    np.testing.assert_allclose(per_dig.t[len(a)] - per_dig.t[len(a) - 1], 1.0 / b.sample_rate, rtol=1e-12)
    np.testing.assert_array_equal(per_dig.soil_groups, np.repeat([0, 1, 2], [len(a), len(b), len(c)]))
    np.testing.assert_array_equal(per_dig.log_index, per_dig.soil_groups)
    np.testing.assert_array_equal(per_dig.contact.ground_height, np.repeat([-1.5, -1.6, -1.5], [len(a), len(b), len(c)]))
    np.testing.assert_array_equal(per_dig.soil.h, np.repeat([0.5, 0.3, 0.3], [len(a), len(b), len(c)]))
    assert np.shape(per_dig.soil.k_s) == ()  # constants: start values only
    np.testing.assert_array_equal(per_dig.cut_length[len(a):len(a) + len(b)], b.cut_length)
    shared = stack_logs([a, c], soil=soils["A"], soil_groups="shared")
    assert shared.soil_groups is None and shared.soil is soils["A"]
    paired = stack_logs([a, b, c], soil_groups=[0, 1, 0])
    np.testing.assert_array_equal(np.unique(paired.soil_groups[paired.log_index == 2]), [0])
    with pytest.raises(ValueError, match="soil_groups: digs must be numbered 0..G-1 without gaps"):
        stack_logs([a, b, c], soil_groups=[0, 2, 0])
    with pytest.raises(ValueError, match=r"soil_groups: expected one dig index per log \(3,\)"):
        stack_logs([a, b, c], soil_groups=[0, 1])
    with pytest.raises(ValueError, match="soil: expected one soil or one per log"):
        stack_logs([a, b, c], soil=[soils["A"], soils["B"]])
    hard = dataclasses.replace(b, contact=dataclasses.replace(b.contact, mode="hard"))
    with pytest.raises(ValueError, match=r"logs\[1\] has contact mode='hard'"):
        stack_logs([a, hard])


# ----------------------------------------------------------------------------- per-dig soil


@pytest.mark.slow
def test_least_squares_per_dig_soil_with_a_shared_machine(ls_per_dig, true_machine, soils, nominal, scen):
    out = ls_per_dig
    assert out.n_digs == 3
    # 15 machine base parameters + 2 per dig (one slice each)
    assert out.base.count == 15 + 3 * 2
    theta = grouped_parameter_vector(true_machine, [soils[k] for k in "ABC"])
    assert theta.shape == (27,) and out.base.parameter_names == grouped_parameter_names(3)
    rel = out.relative_error(theta)
    machine_rows = [i for i, c in enumerate(out.base.independent) if c < 18]
    assert len(machine_rows) == 15 and rel[machine_rows].max() < 1e-6
    # the machine's base parameters are the single-soil ones
    structural = R.structural_base_parameters(nominal, soil=scen.soil, contact=scen.contact)
    assert [out.names[i] for i in machine_rows] == list(structural.names[:15])
    by_dig = out.soil_by_dig()
    for g, key in enumerate("ABC"):
        ks_combined, eps = combined(soils[key])
        entries = by_dig[g]
        assert set(entries) == {f"k_p k_s + {1 / float(soils[key].b * soils[key].h):.6g} k_p mu N", "k_p eps"}
        (_, (est_c, _)), (_, (est_e, _)) = entries.items()
        assert abs(est_c - ks_combined) < 1e-4 * ks_combined, (key, est_c, ks_combined)
        assert abs(est_e - eps) < 1e-4 * eps, (key, est_e, eps)
        assert f"k_p k_s [dig {g}] + " in " ".join(out.soil)
        assert any(s.startswith(f"k_p mu N [dig {g}]: not identifiable on its own; it enters only through k_p k_s [dig {g}]")
                   for s in out.undetermined)
    json.dumps(out.as_dict())


@pytest.mark.slow
def test_equation_error_per_dig_agrees_with_least_squares(ee_per_dig, ls_per_dig, soils):
    out = ee_per_dig
    assert out.n_digs == 3 and len(out.names) == len(out.z) == 18 + 9
    assert out.names[18:24] == ("k_s[dig 0]", "mu N[dig 0]", "eps[dig 0]", "k_s[dig 1]", "mu N[dig 1]", "eps[dig 1]")
    assert out.soil is None and len(out.soils) == 3
    assert np.all(out.relative_residual_rms < 1e-6), out.relative_residual_rms
    beta = ls_per_dig.base.project(out.theta())
    np.testing.assert_allclose(beta, ls_per_dig.estimate, rtol=1e-4)
    # every dig's own soil, not an average: dig 1 (soil 2) is twice as firm
    for g, key in enumerate("ABC"):
        fitted = out.soils[g]
        bh = float(soils[key].b * soils[key].h)
        got = float(fitted.k_p * (fitted.k_s + fitted.mu * fitted.N / bh))
        np.testing.assert_allclose(got, combined(soils[key])[0], rtol=1e-4)
    # 3 null directions of the machine (the masses) plus one mu N per dig
    assert out.undetermined_directions.shape[0] == 3 + 3
    json.dumps(out.as_dict())


def test_two_cut_depths_separate_the_shared_soil(logs, soils, nominal, true_machine):
    both = stack_logs([logs["A"], logs["C"]], soil=[soils["A"], soils["C"]], soil_groups="shared")
    out = fit_least_squares(nominal, *both.fit_arguments(), **both.fit_options())
    assert out.n_digs is None and list(out.soil) == list(R.SOIL_NAMES)
    truth = R.parameter_vector(true_machine, soils["A"])  # same constants, two slices
    for k, name in enumerate(R.SOIL_NAMES):
        est = out.soil[name][0]
        assert abs(est - truth[18 + k]) < 1e-6 * abs(truth[18 + k]), name
    assert not any("k_p mu N" in s and "not identifiable" in s for s in out.undetermined)
    # one depth: k_p mu N is reported as not separable from k_p k_s
    single = stack_logs([logs["A"]], soil=soils["A"], soil_groups="shared")
    one = fit_least_squares(nominal, *single.fit_arguments(), **single.fit_options())
    assert "k_p mu N" not in one.soil
    assert any(s.startswith("k_p mu N: not identifiable on its own; it enters only through k_p k_s + ") for s in one.undetermined)


# ----------------------------------------------------------------------------- held-out prediction


@pytest.mark.slow
def test_held_out_prediction_error(logs, soils, nominal, scen, ls_per_dig, ee_per_dig):
    train = stack_logs([logs["A"], logs["C"]], soil=[soils["A"], soils["C"]], soil_groups="shared")
    shared = fit_least_squares(nominal, *train.fit_arguments(), **train.fit_options())
    held = [logs["D"]]
    # logged at the controller's rate: each force held until the next sample
    good = prediction_error(shared, held, machine=nominal, soil=soils["D"], window_s=0.1, hold="zero-order")
    json.dumps(good)
    assert good["held_out_soil"] == "shared" and good["n_samples"] == len(logs["D"]) == train.t.shape[0]
    assert logs["D"].engaged.mean() > 0.5  # the held-out part digs
    assert max(good["torque"]["relative_rms"]) < 1e-7, good["torque"]
    sim = good["simulation"]
    assert sim["n_windows"] == 6 and sim["non_finite_windows"] == 0
    assert max(sim["rms_rad"]) < 1e-7, sim
    # read as a force varying linearly between samples, the rollouts miss the held forces
    linear = prediction_error(shared, held, machine=nominal, soil=soils["D"], window_s=0.1, hold="linear")["simulation"]
    assert linear["hold"] == ["linear"] and sim["hold"] == ["zero-order"]
    assert max(linear["rms_rad"]) > 10 * max(sim["rms_rad"]), (linear["rms_rad"], sim["rms_rad"])

    # a wrong machine: the fit's soil, but the nominal machine's base parameters
    machine_rows = np.array([c < 18 for c in shared.base.independent])
    nominal_beta = shared.base.project(R.parameter_vector(nominal, scen.soil))
    wrong_fit = dataclasses.replace(shared, estimate=np.where(machine_rows, nominal_beta, shared.estimate))
    wrong = prediction_error(wrong_fit, held, machine=nominal, soil=soils["D"], window_s=0.1, hold="zero-order")
    assert min(wrong["torque"]["relative_rms"]) > 1e-3, wrong["torque"]
    assert max(wrong["torque"]["relative_rms"]) > 1e4 * max(good["torque"]["relative_rms"])
    assert max(wrong["simulation"]["rms_rad"]) > 1e4 * max(sim["rms_rad"])

    # a per-dig fit: the held-out dig's soil is refitted, the machine is what is tested
    bh = float(soils["D"].b * soils["D"].h)
    for fitted, tol in ((ls_per_dig, 1e-7), (ee_per_dig, 1e-6)):
        refit = prediction_error(fitted, held, machine=nominal, soil=soils["D"])
        assert refit["held_out_soil"] == "refit" and refit["simulation"] is None
        assert max(refit["torque"]["relative_rms"]) < tol, (refit["method"], refit["torque"])
        products = refit["logs"][0]["soil_products"]
        np.testing.assert_allclose(products["k_p k_s"] + products["k_p mu N"] / bh, combined(soils["D"])[0], rtol=tol)
    # ... while borrowing dig 1's soil (soil 2) is clearly wrong
    borrowed = prediction_error(ls_per_dig, held, machine=nominal, soil=soils["D"], held_out_soil=1)
    assert borrowed["held_out_soil"] == [1] and max(borrowed["torque"]["relative_rms"]) > 1e-3
    with pytest.raises(ValueError, match="held_out_soil: 'shared' needs a fit with one soil"):
        prediction_error(ls_per_dig, held, machine=nominal, soil=soils["D"], held_out_soil="shared")
    with pytest.raises(ValueError, match=r"held_out_soil\[0\]: the fit has 3 digs"):
        prediction_error(ls_per_dig, held, machine=nominal, soil=soils["D"], held_out_soil=3)
    with pytest.raises(ValueError, match="machine: an LSResult holds base parameters only"):
        prediction_error(shared, held, soil=soils["D"])
    with pytest.raises(ValueError, match="soil: the fit has soil terms"):
        prediction_error(shared, held, machine=nominal)

    # the parameters behind an LS prediction have the fitted base parameters
    theta_m, p = fitted_parameters(shared, nominal, scen.soil)
    np.testing.assert_allclose(shared.base.project(np.concatenate([theta_m, p[0]])), shared.estimate, rtol=1e-10)
    # predict_torques with soil_groups on the per-dig fit: dig 2 is log C
    c = logs["C"]
    pred = predict_torques(ls_per_dig, nominal, c.q, c.qd, c.qdd, soil=soils["C"], contact=c.contact,
                           cut_length=c.cut_length, soil_groups=np.full(len(c), 2))
    tau = joint_torques(nominal, c.q, c.ram_force)
    np.testing.assert_allclose(pred, tau, rtol=0, atol=1e-7 * np.abs(tau).max())


def test_holdout_split(logs):
    all_logs = [logs[k] for k in "ABCD"]
    split = holdout_split(all_logs, 0.25)
    assert split.test_indices == (3,) and split.train_indices == (0, 1, 2) and split.test[0] is logs["D"]
    picked = holdout_split(all_logs, 0.5, seed=0)
    assert len(picked.test) == 2 and set(picked.test_indices) | set(picked.train_indices) == {0, 1, 2, 3}
    assert holdout_split(all_logs, [0, 2]).train_indices == (1, 3)
    with pytest.raises(ValueError, match=r"held_out: a fraction must lie in \(0, 1\)"):
        holdout_split(all_logs, 1.5)
    with pytest.raises(ValueError, match="held_out: index 7 is outside 0..3"):
        holdout_split(all_logs, [7])
    with pytest.raises(ValueError, match="held_out: hold out at least one log and keep at least one"):
        holdout_split(all_logs, [0, 1, 2, 3])
    with pytest.raises(ValueError, match="need at least two logs"):
        holdout_split(all_logs[:1], 0.5)


# ----------------------------------------------------------------------------- bad soil_groups


def test_bad_soil_groups_are_refused(per_dig, nominal):
    args = per_dig.fit_arguments()
    opts = per_dig.fit_options()
    n = per_dig.t.shape[0]
    good = per_dig.soil_groups
    cases = [
        (good[:-1], rf"soil_groups: expected shape \({n},\)"),
        (good.reshape(-1, 1), r"soil_groups: expected shape"),
        (np.where(np.arange(n) == 4, -1, good), r"soil_groups\[4\]: dig indices must be >= 0, got -1"),
        (np.where(good == 1, 3, good), r"soil_groups: digs must be numbered 0..G-1 without gaps; no sample has dig 1"),
        (good.astype(float), r"soil_groups: expected integers"),
    ]
    for groups, message in cases:
        with pytest.raises(ValueError, match=message):
            fit_least_squares(nominal, *args, **{**opts, "soil_groups": groups})
        with pytest.raises(ValueError, match=message):
            E.equation_problem(nominal, *args, **{**opts, "soil_groups": groups})
    with pytest.raises(ValueError, match="soil_groups: one soil per dig needs a soil"):
        fit_least_squares(nominal, *args, soil_groups=good)
    with pytest.raises(ValueError, match="soil_groups: one soil per dig needs a soil"):
        E.fit_equation_error(nominal, *args, soil_groups=good)
    with pytest.raises(ValueError, match=r"soil_groups\[0\]: the fit has 3 digs \(0..2\), got 5"):
        check_soil_groups(np.full(4, 5), 4, n_digs=3)
    with pytest.raises(ValueError, match=r"soil.k_s: must be a scalar or \(3,\)"):
        E.equation_problem(nominal, *args, **{**opts, "soil": dataclasses.replace(opts["soil"], k_s=np.ones(2))})
