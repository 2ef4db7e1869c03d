"""The Monte-Carlo sampling spec: validation, round trip, determinism, distributions."""

import copy
import math
import tomllib

import numpy as np
import pytest
import tomli_w
from scipy import stats

from exdyn_jax.soil_classes import SOIL_CLASSES, SOIL_PROPERTIES
from montecarlo.spec import (
    NON_SOIL_PARAMETERS,
    MonteCarloSpec,
    SpecError,
    default_spec_path,
    draw_samples,
    load_spec,
    spec_from_dict,
    spec_to_dict,
)

SRC = "soils.toml"


def base() -> dict:
    return {
        "classes": {"dry_sand": 0.25, "silty_clay": 0.5, "stiff_clay": 0.25},
        "models": {"alekseeva": 0.5, "fee": 0.5},
        "parameters": {"cut_depth": {"dist": "uniform", "low": 0.3, "high": 0.6}},
    }


def full() -> dict:
    """Every distribution kind, a by_class entry and a directly given delta."""
    d = base()
    d["description"] = "test spec"
    d["models"] = {"alekseeva": 1, "fee": 2, "zelenin": 1}
    d["parameters"].update({
        "ground_height": {"dist": "normal", "mean": -1.5, "std": 0.1},
        "eps": {"dist": "lognormal", "median": 40000.0, "log_std": 0.3},
        "phi": {"dist": "truncnormal", "mean": 0.5, "std": 0.1, "low": 0.2, "high": 0.7,
                "by_class": {"stiff_clay": {"dist": "uniform", "low": 0.05, "high": 0.2}}},
        "delta": {"by_class": {"dry_sand": {"dist": "uniform", "low": 0.2, "high": 0.3}}},
        "kp_scale": {"dist": "truncnormal", "mean": 1.0, "std": 0.1, "low": 0.7, "high": 1.3},
    })
    return d


def spec(d=None) -> MonteCarloSpec:
    return spec_from_dict(base() if d is None else d, source=SRC)


# ----------------------------------------------------------------------------- loading and round trip


def test_shipped_example_loads_and_draws():
    s = load_spec(default_spec_path())
    assert s.source.endswith("soils.toml")
    assert {"silty_clay", "stiff_clay", "dry_sand", "dense_sand"} <= {c for c, w in s.classes.items() if w > 0}
    assert set(s.models) == {"alekseeva", "fee", "zelenin"}
    names = s.sampled_names()
    assert names[: len(SOIL_PROPERTIES)] == SOIL_PROPERTIES
    assert {"cut_depth", "mass_offset"} <= set(names)
    smp = draw_samples(s, 2000, 1)
    assert len(smp) == 2000 and tuple(smp.values) == names
    assert 0.3 <= smp.values["cut_depth"].min() and smp.values["cut_depth"].max() <= 0.6
    assert 0.0 <= smp.values["mass_offset"].min() and smp.values["mass_offset"].max() <= 0.2
    for v in smp.values.values():
        assert v.dtype == np.float64 and np.all(np.isfinite(v))
    assert set(np.unique(smp.model)) == {"alekseeva", "fee", "zelenin"}
    assert s.unused() == {}


@pytest.mark.parametrize("make", [base, full])
def test_round_trip_through_dict_and_toml(make):
    s = spec(make())
    d = spec_to_dict(s)
    assert spec_from_dict(d, source=SRC) == s
    again = spec_from_dict(tomllib.loads(tomli_w.dumps(d)), source=SRC)
    assert again == s
    assert spec_to_dict(again) == d


def test_round_trip_keeps_the_samples(tmp_path):
    s = spec(full())
    p = tmp_path / "spec.toml"
    p.write_text(tomli_w.dumps(spec_to_dict(s)))
    assert draw_samples(load_spec(p), 500, 3) == draw_samples(s, 500, 3)


def test_defaults_and_shorthands():
    s = spec_from_dict({"classes": "silty_clay"})
    assert s.classes == {"silty_clay": 1.0} and s.models == {"alekseeva": 1.0}
    assert s.sampled_names() == (*SOIL_PROPERTIES, "delta_ratio", "adhesion_ratio")
    assert spec_from_dict({"classes": {"gravel": 2, "soft_clay": 6}}).class_probabilities() == {"gravel": 0.25, "soft_clay": 0.75}


# ----------------------------------------------------------------------------- determinism


def test_sample_depends_only_on_seed_and_index():
    s = spec(full())
    a = draw_samples(s, 1000, 7).slice(200, 300)
    b = draw_samples(s, 300, 7).slice(200, 300)
    assert a == b and a.start == 200 and len(a) == 100
    np.testing.assert_array_equal(a.index, np.arange(200, 300))
    assert draw_samples(s, 100, 7, start=200) == a
    # chunked draws concatenate to the whole
    chunks = [draw_samples(s, 250, 7, start=k) for k in range(0, 1000, 250)]
    whole = draw_samples(s, 1000, 7)
    for k, c in zip(range(0, 1000, 250), chunks):
        assert c == whole.slice(k, k + 250)
    assert not np.array_equal(draw_samples(s, 300, 8).values["phi"], draw_samples(s, 300, 7).values["phi"])


def test_adding_a_parameter_leaves_the_other_draws_alone():
    d = base()
    s1 = spec(d)
    d["parameters"]["kf"] = {"dist": "uniform", "low": 0.0, "high": 0.5}
    s2 = spec(d)
    a, b = draw_samples(s1, 500, 11), draw_samples(s2, 500, 11)
    np.testing.assert_array_equal(a.soil_class, b.soil_class)
    for k in a.values:
        np.testing.assert_array_equal(a.values[k], b.values[k])
    assert "kf" in b.values and "kf" not in a.values


def test_draws_are_vectorised(monkeypatch):
    """A draw makes the same number of quantile calls for 2 000 samples as for
    100 000 (every class occurs in both): one array call per quantity and
    class, not one per sample."""
    import montecarlo.spec as spec_module

    calls = []
    for cls in (spec_module.Uniform, spec_module.Normal, spec_module.LogNormal, spec_module.TruncNormal):
        real = cls.quantile

        def counted(self, u, real=real):
            calls.append(np.size(u))
            return real(self, u)

        monkeypatch.setattr(cls, "quantile", counted)
    s = load_spec(default_spec_path())
    counts = []
    for n in (2_000, 100_000):
        calls.clear()
        smp = draw_samples(s, n, 0)
        assert len(smp) == n
        counts.append(len(calls))
    assert counts[0] == counts[1] > 0


# ----------------------------------------------------------------------------- mixtures and classes


def _binomial_ok(count, n, p):
    return abs(count - n * p) <= 5 * math.sqrt(n * p * (1 - p)) + 1


def test_class_and_model_mixture_proportions():
    d = base()
    d["classes"] = {"dry_sand": 1, "silty_clay": 2, "stiff_clay": 1, "gravel": 0}
    d["models"] = {"alekseeva": 0.2, "fee": 0.5, "zelenin": 0.3}
    s = spec(d)
    n = 20000
    smp = draw_samples(s, n, 5)
    for c, p in s.class_probabilities().items():
        assert _binomial_ok(np.sum(smp.soil_class == c), n, p), c
    assert not np.any(smp.soil_class == "gravel")  # weight 0: never drawn
    for m, p in s.model_probabilities().items():
        assert _binomial_ok(np.sum(smp.model == m), n, p), m
    assert smp.soil_class.dtype.kind == "U" and smp.model.dtype.kind == "U"


def test_default_draws_lie_in_each_class_range_and_keep_the_correlations():
    classes = list(SOIL_CLASSES)
    s = spec({"classes": {c: 1.0 for c in classes}})
    smp = draw_samples(s, 20000, 2)
    v = smp.values
    for c in classes:
        rows = smp.soil_class == c
        assert rows.sum() > 1000
        rng = SOIL_CLASSES[c].ranges
        for name in ("density", "phi", "cohesion", "blow_count", "k_s", "eps", "delta_ratio", "adhesion_ratio"):
            lo, hi = rng[name]
            x = v[name][rows]
            assert lo <= x.min() and x.max() <= hi, (c, name)
            if hi > lo:  # spread over the range, not stuck at a point
                assert x.max() - x.min() > 0.9 * (hi - lo), (c, name)
    np.testing.assert_allclose(v["delta"], v["delta_ratio"] * v["phi"], rtol=1e-15)
    np.testing.assert_allclose(v["adhesion"], v["adhesion_ratio"] * v["cohesion"], rtol=1e-15)
    pos = v["phi"] > 0
    for c in classes:
        rows = (smp.soil_class == c) & pos
        lo, hi = SOIL_CLASSES[c].ranges["delta_ratio"]
        r = v["delta"][rows] / v["phi"][rows]
        assert lo - 1e-12 <= r.min() and r.max() <= hi + 1e-12


def test_by_class_overrides_only_that_class_and_direct_delta():
    s = spec(full())
    smp = draw_samples(s, 6000, 9)
    v, cls = smp.values, smp.soil_class
    clay = cls == "stiff_clay"
    assert 0.05 <= v["phi"][clay].min() and v["phi"][clay].max() <= 0.2
    assert 0.2 <= v["phi"][~clay].min() and v["phi"][~clay].max() <= 0.7
    sand = cls == "dry_sand"
    assert 0.2 <= v["delta"][sand].min() and v["delta"][sand].max() <= 0.3
    # where delta is drawn directly the ratio column holds the implied delta / phi
    np.testing.assert_allclose(v["delta_ratio"][sand], v["delta"][sand] / v["phi"][sand])
    silty = cls == "silty_clay"
    lo, hi = SOIL_CLASSES["silty_clay"].ranges["delta_ratio"]
    assert lo <= v["delta_ratio"][silty].min() and v["delta_ratio"][silty].max() <= hi
    np.testing.assert_allclose(v["delta"][silty], v["delta_ratio"][silty] * v["phi"][silty])
    assert s.derived_in("delta", "silty_clay") and not s.derived_in("delta", "dry_sand")


# ----------------------------------------------------------------------------- distributions


def test_distribution_moments_and_bounds():
    d = base()
    d["parameters"].update({
        "ground_height": {"dist": "normal", "mean": -1.5, "std": 0.2},
        "k_s": {"dist": "lognormal", "median": 60000.0, "log_std": 0.4},
        "kd_scale": {"dist": "truncnormal", "mean": 1.0, "std": 0.3, "low": 0.8, "high": 1.5},
        "kf": {"dist": "uniform", "low": 0.1, "high": 0.4},
    })
    n = 40000
    v = draw_samples(spec(d), n, 123).values
    g = v["ground_height"]
    assert abs(g.mean() + 1.5) < 5 * 0.2 / math.sqrt(n)
    assert abs(g.std(ddof=1) / 0.2 - 1) < 5 / math.sqrt(2 * n)
    assert abs(stats.skew(g)) < 5 * math.sqrt(6 / n)
    ks = v["k_s"]
    assert abs(np.mean(ks < 60000.0) - 0.5) < 5 * 0.5 / math.sqrt(n)  # the median
    assert abs(np.log(ks).std(ddof=1) / 0.4 - 1) < 5 / math.sqrt(2 * n)
    assert ks.min() > 0
    kd = v["kd_scale"]
    assert 0.8 <= kd.min() and kd.max() <= 1.5
    ref = stats.truncnorm((0.8 - 1.0) / 0.3, (1.5 - 1.0) / 0.3, loc=1.0, scale=0.3)
    assert abs(kd.mean() - ref.mean()) < 5 * ref.std() / math.sqrt(n)
    assert stats.kstest(kd, ref.cdf).pvalue > 1e-4
    kf = v["kf"]
    assert 0.1 <= kf.min() and kf.max() <= 0.4
    assert stats.kstest(kf, stats.uniform(0.1, 0.3).cdf).pvalue > 1e-4


def test_truncnormal_far_tail_stays_inside_its_bounds():
    d = base()
    d["parameters"]["cohesion"] = {"dist": "truncnormal", "mean": 0.0, "std": 1000.0, "low": 30000.0, "high": 31000.0}
    x = draw_samples(spec(d), 5000, 4).values["cohesion"]
    assert np.all(np.isfinite(x)) and 30000.0 <= x.min() and x.max() <= 31000.0
    assert np.median(x) < 30100.0  # piled against the near bound, like an exponential


# ----------------------------------------------------------------------------- unused


def test_unused_names_parameters_no_model_reads():
    d = base()
    d["models"] = {"alekseeva": 1.0, "zelenin": 0.0}
    d["parameters"]["blow_count"] = {"dist": "uniform", "low": 2.0, "high": 6.0}
    d["parameters"]["k_s"] = {"dist": "uniform", "low": 1e4, "high": 5e4}
    u = spec(d).unused()
    assert set(u) == {"blow_count"} and "zelenin" in u["blow_count"]
    d["models"]["zelenin"] = 0.5
    assert spec(d).unused() == {}
    d["parameters"]["delta"] = {"dist": "uniform", "low": 0.1, "high": 0.2}
    d["models"] = {"fee": 1}
    d["parameters"]["adhesion_ratio"] = {"dist": "uniform", "low": 0.3, "high": 0.7}
    assert spec(d).unused().keys() == {"blow_count", "k_s"}


# ----------------------------------------------------------------------------- validation


def _set(path, value):
    """A mutation of ``base()``: set ``path`` (dotted) to ``value`` (``...`` deletes)."""

    def mutate(d):
        *head, last = path.split(".")
        t = d
        for k in head:
            t = t.setdefault(k, {})
        if value is ...:
            del t[last]
        else:
            t[last] = copy.deepcopy(value)
        return d

    return mutate


U = lambda lo, hi: {"dist": "uniform", "low": lo, "high": hi}
N = lambda m, s: {"dist": "normal", "mean": m, "std": s}
T = lambda m, s, lo, hi: {"dist": "truncnormal", "mean": m, "std": s, "low": lo, "high": hi}

BAD = [
    ("unknown section", _set("classez", {"dry_sand": 1}), ["classez", "unknown section"]),
    ("missing classes", _set("classes", ...), ["classes: missing"]),
    ("classes not a table", _set("classes", 3), ["classes: must be a table"]),
    ("empty classes", _set("classes", {}), ["classes: must name at least one"]),
    ("unknown class", _set("classes.sand", 1.0), ["classes.sand", "unknown soil class"]),
    ("unknown model", _set("models.reece", 1.0), ["models.reece", "unknown model"]),
    ("negative weight", _set("classes.dry_sand", -0.1), ["classes.dry_sand", ">= 0"]),
    ("zero weights", _set("models", {"fee": 0.0, "alekseeva": 0}), ["models", "all zero"]),
    ("nan weight", _set("classes.dry_sand", float("nan")), ["classes.dry_sand", "finite"]),
    ("bool weight", _set("models.fee", True), ["models.fee", "finite number"]),
    ("parameters not a table", _set("parameters", 1), ["parameters: must be a table"]),
    ("unknown parameter", _set("parameters.phy", U(0.2, 0.4)), ["parameters.phy", "unknown parameter", "did you mean phi"]),
    ("parameter not a table", _set("parameters.phi", 0.5), ["parameters.phi", "must be a table"]),
    ("no distribution", _set("parameters.phi", {}), ["parameters.phi", "no distribution"]),
    ("missing dist", _set("parameters.phi", {"low": 0.2, "high": 0.4}), ["parameters.phi.dist: missing"]),
    ("unknown dist", _set("parameters.phi", {"dist": "beta", "low": 0.2, "high": 0.4}), ["parameters.phi.dist", "unknown distribution"]),
    ("unknown key", _set("parameters.phi", {**U(0.2, 0.4), "mean": 0.3}), ["parameters.phi.mean", "unknown key"]),
    ("missing key", _set("parameters.phi", {"dist": "uniform", "low": 0.2}), ["parameters.phi.high: missing"]),
    ("empty range", _set("parameters.phi", U(0.5, 0.4)), ["parameters.phi.low", "empty range"]),
    ("one-point range", _set("parameters.cut_depth", U(0.4, 0.4)), ["parameters.cut_depth.low", "empty range"]),
    ("empty truncation", _set("parameters.cut_depth", T(0.4, 0.1, 0.5, 0.5)), ["parameters.cut_depth.low", "empty range"]),
    ("infinite", _set("parameters.cut_depth.high", float("inf")), ["parameters.cut_depth.high", "finite number"]),
    ("nan", _set("parameters.cut_depth.low", float("nan")), ["parameters.cut_depth.low", "finite number"]),
    ("string number", _set("parameters.cut_depth.low", "0.3"), ["parameters.cut_depth.low", "finite number"]),
    ("zero std", _set("parameters.ground_height", N(-1.5, 0.0)), ["parameters.ground_height.std", "positive"]),
    ("negative std", _set("parameters.kd_scale", T(1.0, -0.1, 0.5, 1.5)), ["parameters.kd_scale.std", "positive"]),
    ("lognormal median", _set("parameters.eps", {"dist": "lognormal", "median": 0.0, "log_std": 0.2}), ["parameters.eps.median", "positive"]),
    ("lognormal log_std", _set("parameters.eps", {"dist": "lognormal", "median": 4e4, "log_std": 0.0}), ["parameters.eps.log_std", "positive"]),
    ("normal cohesion", _set("parameters.cohesion", N(20e3, 5e3)), ["parameters.cohesion.dist", "below", "truncnormal"]),
    ("negative cohesion", _set("parameters.cohesion", T(20e3, 5e3, -1.0, 40e3)), ["parameters.cohesion.low", "cohesion must lie in [0, inf) Pa"]),
    ("negative density", _set("parameters.density", U(0.0, 1800.0)), ["parameters.density.low", "(0, inf)"]),
    ("phi above pi/2", _set("parameters.phi", U(0.2, 1.7)), ["parameters.phi.high", "phi must lie in [0, 1.5708) rad"]),
    ("phi at pi/2", _set("parameters.phi", U(0.2, math.pi / 2)), ["parameters.phi.high"]),
    ("phi lognormal", _set("parameters.phi", {"dist": "lognormal", "median": 0.5, "log_std": 0.1}), ["parameters.phi.dist", "above"]),
    ("delta negative", _set("parameters.delta", U(-0.1, 0.3)), ["parameters.delta.low"]),
    ("ratio above 1", _set("parameters.delta_ratio", U(0.5, 1.2)), ["parameters.delta_ratio.high", "[0, 1]"]),
    ("negative scale", _set("parameters.kp_scale", U(-0.5, 1.5)), ["parameters.kp_scale.low", "kp_scale must lie in (0, inf)"]),
    ("zero scale", _set("parameters.mass_scale", U(0.0, 1.1)), ["parameters.mass_scale.low"]),
    ("normal scale", _set("parameters.kd_scale", N(1.0, 0.1)), ["parameters.kd_scale.dist", "below"]),
    ("mass offset -1", _set("parameters.mass_offset", U(-1.0, 0.2)), ["parameters.mass_offset.low"]),
    ("negative kf", _set("parameters.kf", U(-0.1, 0.2)), ["parameters.kf.low"]),
    ("by_class non-soil", _set("parameters.cut_depth.by_class", {"dry_sand": U(0.3, 0.4)}), ["parameters.cut_depth.by_class", "not one"]),
    ("by_class empty", _set("parameters.phi", {"by_class": {}}), ["parameters.phi.by_class"]),
    ("by_class unknown class", _set("parameters.phi.by_class", {"sand": U(0.3, 0.4)}), ["parameters.phi.by_class.sand", "unknown soil class"]),
    ("by_class not in mixture", _set("parameters.phi.by_class", {"gravel": U(0.6, 0.7)}), ["parameters.phi.by_class.gravel", "not in [classes]"]),
    ("by_class bad entry", _set("parameters.phi.by_class", {"dry_sand": U(0.7, 0.6)}), ["parameters.phi.by_class.dry_sand.low"]),
    ("description", _set("description", 3), ["description: must be a string"]),
    ("no FEE wedge", _set("parameters.phi", U(0.2, 1.2)), ["parameters.phi: with the fee model", "dry_sand", "phi + delta <="]),
    ("no FEE wedge, direct delta", _set("parameters.delta", {"by_class": {"dry_sand": U(0.2, 1.5)}}),
     ["parameters.delta.by_class.dry_sand: with the fee model"]),
]


@pytest.mark.parametrize("label, mutate, expected", BAD, ids=[b[0] for b in BAD])
def test_invalid_specs_name_the_file_and_entry(label, mutate, expected):
    with pytest.raises(SpecError) as info:
        spec_from_dict(mutate(base()), source=SRC)
    msg = str(info.value)
    assert msg.startswith(f"{SRC}: "), msg
    for part in expected:
        assert part in msg, (part, msg)


def test_a_ratio_with_no_effect_is_an_error():
    d = base()
    d["parameters"]["delta"] = U(0.1, 0.3)
    d["parameters"]["delta_ratio"] = U(0.5, 0.8)
    with pytest.raises(SpecError, match=r"soils.toml: parameters.delta_ratio: has no effect"):
        spec(d)
    d = base()
    d["parameters"]["adhesion"] = {"by_class": {"silty_clay": U(5e3, 2e4)}}
    d["parameters"]["adhesion_ratio"] = {"by_class": {"silty_clay": U(0.3, 0.5)}}
    with pytest.raises(SpecError, match=r"parameters.adhesion_ratio.by_class.silty_clay: has no effect"):
        spec(d)
    # a ratio for every class while the property is direct in one class only: still used elsewhere
    d["parameters"]["adhesion_ratio"] = U(0.3, 0.5)
    spec(d)


def test_fee_wedge_only_matters_with_the_fee_model():
    d = base()
    d["parameters"]["phi"] = U(0.2, 1.2)
    d["models"] = {"alekseeva": 1.0, "fee": 0.0}
    s = spec(d)
    assert draw_samples(s, 100, 0).values["phi"].max() <= 1.2


def test_direct_construction_is_validated_and_spec_default_name():
    with pytest.raises(SpecError, match=r"^spec: classes.dry_sand: weight must be >= 0"):
        MonteCarloSpec(classes={"dry_sand": -1.0})
    with pytest.raises(SpecError, match=r"^spec: parameters.foo: unknown parameter"):
        spec_from_dict({"classes": "gravel", "parameters": {"foo": U(0, 1)}})


def test_load_spec_errors_name_the_file(tmp_path):
    with pytest.raises(SpecError, match="nope.toml: no such spec file"):
        load_spec(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[classes\n")
    with pytest.raises(SpecError, match="bad.toml: cannot parse TOML"):
        load_spec(bad)
    bad.write_text('[classes]\ndry_sand = 1\n[parameters.phi]\ndist = "uniform"\nlow = 0.4\nhigh = 0.3\n')
    with pytest.raises(SpecError, match=r"bad.toml: parameters.phi.low: must be below high"):
        load_spec(bad)


@pytest.mark.parametrize("kw, field", [({"n": -1}, "n"), ({"n": 2.5}, "n"), ({"seed": -1}, "seed"),
                                       ({"seed": True}, "seed"), ({"seed": 2**64}, "seed"), ({"start": -3}, "start")])
def test_draw_samples_rejects_bad_arguments(kw, field):
    args = {"n": 10, "seed": 0} | kw
    start = args.pop("start", 0)
    with pytest.raises(ValueError, match=rf"^{field}: "):
        draw_samples(spec(), args["n"], args["seed"], start=start)


def test_empty_draw_and_names():
    s = spec(full())
    smp = draw_samples(s, 0, 0)
    assert len(smp) == 0 and tuple(smp.values) == s.sampled_names()
    assert set(s.sampled_names()) - set(SOIL_PROPERTIES) - {"delta_ratio", "adhesion_ratio"} == {"cut_depth", "ground_height", "kp_scale"}
    assert all(n in NON_SOIL_PARAMETERS for n in ("cut_depth", "ground_height", "kp_scale"))
