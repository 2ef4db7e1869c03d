"""Soil models behind one interface (FEE, Zelenin, mixed), soil classes and presets,
and their TOML form. float64 (tests/conftest.py)."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from exdyn_jax import scenario as sc
from exdyn_jax import soil as soil_lib
from exdyn_jax.config_io import (
    ConfigError,
    load_soil,
    save_soil,
    soil_from_dict,
    soil_to_dict,
)
from exdyn_jax.reference import Reference, sample_reference
from exdyn_jax.simulation import simulate
from exdyn_jax.soil import (
    SOIL_MODELS,
    AlekseevaSoil,
    FEESoil,
    MixedSoil,
    SoilContact,
    ZeleninSoil,
    fee_factors,
    fee_failure_angle,
    fee_force,
    identifiable_products,
    mixed_soil,
    resistance_magnitude,
    silty_clay_1996,
    soil_model_name,
    tip_force,
    zelenin_force,
)
from exdyn_jax.soil_classes import (
    DEFAULT_CUTTING_ANGLE,
    DEFAULT_RAKE,
    PRESET_NAMES,
    SOIL_CLASSES,
    SOIL_PROPERTIES,
    SoilClass,
    make_soil,
    soil_preset,
)

RAD = math.radians
G = 9.81
CONTACT = SoilContact(ground_height=-1.5)
# an engaged state: the edge 0.2 m below the ground (engagement 1 - 5e-5), dragging toward the
# machine and slightly down, the bucket 42 % full (cut 0.8 m of the 1.90 m that fill it)
POS = jnp.array([5.5, -1.7])
VEL = jnp.array([-0.5, -0.05])
CUT = 0.8


def fee_hand(rho, phi, delta, beta, c, ca, gamma, d, w, q):
    """McKyes' F written out from docs/soil-models.md (plain numpy), N; inf where the wedge is impossible."""
    cot = lambda a: 1.0 / np.tan(a)  # noqa: E731
    den = np.cos(beta + delta) + np.sin(beta + delta) * cot(rho + phi)
    n_gamma = (cot(beta) + cot(rho)) / (2 * den)
    n_c = (1 + cot(rho) * cot(rho + phi)) / den
    n_q = (cot(beta) + cot(rho)) / den
    n_ca = (1 - cot(beta) * cot(rho + phi)) / den
    F = w * (gamma * G * d**2 * n_gamma + c * d * n_c + q * d * n_q + ca * d * n_ca)
    return np.where(den > 0, F, np.inf)


def fee_soil(phi, delta, rake, c, ca, density, h, b=1.0, q=0.0):
    f = lambda v: np.asarray(v, dtype=np.float64)  # noqa: E731
    return FEESoil(
        phi=f(phi), cohesion=f(c), delta=f(delta), adhesion=f(ca), surcharge=f(q), rake=f(rake),
        b=f(b), h=f(h), V_b=f(0.58), density=f(density), direction_offset=f(0.1), gravity=f(G),
    )


# ----------------------------------------------------------------------------- FEE


def test_fee_hand_checked_value():
    """phi 30, delta 20, rake 60 deg, c 10 kPa, c_a 5 kPa, 1800 kg/m^3, d 0.3 m, w 1 m, q 0."""
    phi, delta, beta = RAD(30), RAD(20), RAD(60)
    soil = fee_soil(phi, delta, beta, 10e3, 5e3, 1800.0, 0.3)
    # at rho = 30 deg: cot rho = sqrt 3, cot(rho + phi) = cot 60 = 1/sqrt 3, cot beta = 1/sqrt 3
    s3 = math.sqrt(3.0)
    den = math.cos(RAD(80)) + math.sin(RAD(80)) / s3  # 0.742227
    n_gamma = (1 / s3 + s3) / (2 * den)  # 1.555724
    n_c = (1 + s3 / s3) / den  # 2.694593
    n_q = 2 * n_gamma
    n_ca = (1 - 1 / 3) / den  # 0.898198
    F30 = 1.0 * (1800 * G * 0.3**2 * n_gamma + 10e3 * 0.3 * n_c + 0.0 + 5e3 * 0.3 * n_ca)
    assert F30 == pytest.approx(11903.46, abs=0.01)  # worked by hand
    got = [float(x) for x in fee_factors(soil, RAD(30))]
    np.testing.assert_allclose(got, [n_gamma, n_c, n_q, n_ca], rtol=1e-12)
    F, F_h, F_v = (float(x) for x in fee_force(soil, rho=RAD(30)))
    assert F == pytest.approx(F30, rel=1e-12)
    assert F_h == pytest.approx(F30 * math.sin(RAD(80)), rel=1e-12)  # McKyes' components
    assert F_v == pytest.approx(F30 * math.cos(RAD(80)), rel=1e-12)

    # the failure angle minimises F: brute force on a dense grid of the admissible rho
    rho = np.linspace(1e-4, math.pi - beta - delta - phi - 1e-6, 2_000_001)
    Fd = fee_hand(rho, phi, delta, beta, 10e3, 5e3, 1800.0, 0.3, 1.0, 0.0)
    k = np.argmin(Fd)
    F_min, rho_min = Fd[k], rho[k]
    F_soft, F_h, F_v = (float(x) for x in fee_force(soil))
    # the closed-form minimum equals the brute-force one (to the dense grid's resolution)
    assert F_soft == pytest.approx(F_min, rel=1e-10)
    assert F_soft <= F_min
    assert F_h == pytest.approx(F_soft * math.sin(RAD(80)), rel=1e-12)
    assert float(fee_failure_angle(soil)) == pytest.approx(rho_min, abs=1e-5)
    assert F30 > F_min  # rho = 30 deg is near but not at the minimum (30.26 deg)


def test_fee_closed_form_minimum_over_soils():
    """For phi 0-45 deg, delta/phi 0.5-1, rake 30-80 deg, any c, c_a, q, the closed-form
    minimum over rho equals a brute-force minimum on a dense grid. One vmapped batch."""
    rng = np.random.default_rng(7)
    n = 200
    phi = np.radians(rng.uniform(0, 45, n))
    delta = rng.uniform(0.5, 1.0, n) * phi
    rake = np.radians(rng.uniform(30, 80, n))
    c = rng.uniform(0, 100e3, n) * (rng.uniform(size=n) < 0.7)
    ca = rng.uniform(0.3, 0.8, n) * c
    q = rng.uniform(0, 40e3, n) * (rng.uniform(size=n) < 0.5)
    gamma = rng.uniform(1400, 2200, n)
    d = rng.uniform(0.1, 0.6, n)
    batch = jax.tree_util.tree_map(lambda x: np.broadcast_to(x, (n,)), fee_soil(phi, delta, rake, c, ca, gamma, d, b=0.61, q=q))
    F_soft = np.asarray(jax.jit(jax.vmap(lambda s: fee_force(s)[0]))(batch))
    rho = np.linspace(1e-4, RAD(89.99), 100_001)
    for i in range(n):
        F_min = fee_hand(rho, phi[i], delta[i], rake[i], c[i], ca[i], gamma[i], d[i], 0.61, q[i]).min()
        rel = F_soft[i] / F_min - 1
        # never above the grid's minimum, and below it only by the grid's resolution (9e-4 deg)
        assert -1e-7 <= rel <= 1e-12, (i, rel)


def test_fee_resistance_uses_bucket_contents_as_surcharge():
    soil = soil_preset("sandy_loam", "fee")
    bh = float(soil.b * soil.h)
    for L in (0.0, 0.8, 5.0):  # empty, partly full, past full (capped)
        V_s = min(bh * L, 0.58)
        q = float(soil.surcharge) + float(soil.density) * G * V_s / bh
        want = float(fee_force(soil, soil.h, q)[0])
        hard = SoilContact(mode="hard")
        assert float(resistance_magnitude(soil, L, hard)) == pytest.approx(want, rel=1e-13)
    full = float(resistance_magnitude(soil, 5.0, SoilContact(mode="hard")))
    empty = float(resistance_magnitude(soil, 0.0, SoilContact(mode="hard")))
    assert full > 2 * empty  # a full bucket's weight on the wedge matters


# ----------------------------------------------------------------------------- Zelenin


def test_zelenin_formula():
    # C = 6, h = 0.3 m = 30 cm, b = 0.61 m, alpha = 45 deg, z = 1:
    # P = 10 * 6 * 30^1.35 * (1 + 2.6 * 0.61) * (1 + 0.0075 * 45) * 1
    #   = 10 * 6 * 98.6538 * 2.586 * 1.3375 = 20 473.3 N
    f = lambda v: np.asarray(v, dtype=np.float64)  # noqa: E731
    soil = ZeleninSoil(blow_count=f(6.0), cutting_angle=f(RAD(45)), b=f(0.61), h=f(0.3), V_b=f(0.58),
                       density=f(1800.0), direction_offset=f(0.1), edge_factor=f(1.0))
    want = 10 * 6 * 30**1.35 * (1 + 2.6 * 0.61) * (1 + 0.0075 * 45) * 1.0
    assert want == pytest.approx(20473.3, abs=0.1)
    assert float(zelenin_force(soil)) == pytest.approx(want, rel=1e-13)
    # cutting only: the same at any cut length; z scales it; alpha enters in degrees
    for L in (0.0, 1.0, 4.0):
        assert float(resistance_magnitude(soil, L, CONTACT)) == pytest.approx(want, rel=1e-13)
    assert float(zelenin_force(dataclasses.replace(soil, edge_factor=f(1.5)))) == pytest.approx(1.5 * want, rel=1e-13)
    at30 = float(zelenin_force(dataclasses.replace(soil, cutting_angle=f(RAD(30)))))
    assert at30 / want == pytest.approx((1 + 0.0075 * 30) / (1 + 0.0075 * 45), rel=1e-13)
    assert float(zelenin_force(soil, depth=0.6)) == pytest.approx(want * 2**1.35, rel=1e-13)


# ----------------------------------------------------------------------------- presets

# docs/soil-models.md: Alekseeva-form k_s of Zelenin's categories, Pa (IV is "500+": taken as 500)
CATEGORY_KS = {"I": (10e3, 60e3), "II": (50e3, 150e3), "III": (120e3, 300e3), "IV": (250e3, 500e3)}
# each class's categories, from the published category list and its table's blow counts
CLASS_CATEGORIES = {
    "dry_sand": ("I",),  # sand, C 1-4
    "dense_sand": ("I", "II"),  # C 2-5
    "sandy_loam": ("I", "II"),  # sandy loam is I, the table's C 3-6 reaches II
    "silty_clay": ("II", "III"),  # C 5-12: loam to heavy loam
    "soft_clay": ("II",),
    "medium_clay": ("III",),
    "stiff_clay": ("IV",),  # hard clay
    "gravel": ("II", "III"),  # fine gravel II, gravel III
}
# The FEE is a 2-D quasi-static wedge: no side crescents beside a 0.61 m wide cut, no
# inertia, no penetration of the edge or teeth, and a granular soil's blow count also
# measures interlocking that phi does not carry. It may sit up to this factor below the
# band's lower end (measured: gravel 0.56, clays 0.72-0.84, sands, loam and silty clay inside).
FEE_BELOW_BAND = 2.5


def test_class_names_and_ranges():
    assert tuple(SOIL_CLASSES) == ("dry_sand", "dense_sand", "sandy_loam", "silty_clay", "soft_clay",
                                   "medium_clay", "stiff_clay", "gravel")
    assert PRESET_NAMES == (*SOIL_CLASSES, "silty_clay_1996")
    assert set(CLASS_CATEGORIES) == set(SOIL_CLASSES)
    # the clay split by undrained strength, kPa
    for name, (lo, hi) in {"soft_clay": (12.5, 25), "medium_clay": (25, 50), "stiff_clay": (50, 100)}.items():
        assert SOIL_CLASSES[name].ranges["cohesion"] == (lo * 1e3, hi * 1e3)
    for cls in SOIL_CLASSES.values():
        r = cls.ranges
        assert r["phi"][1] < math.pi / 2 and 0 <= r["delta_ratio"][0] <= r["delta_ratio"][1] <= 1
        assert 0 <= r["adhesion_ratio"][0] <= r["adhesion_ratio"][1] <= 1
        g_lo, g_hi = r["density"][0] * G, r["density"][1] * G
        assert r["eps"] == pytest.approx((g_lo, 4 * g_hi))  # 1-4 times gamma g
        c = cls.central()
        assert tuple(c) == SOIL_PROPERTIES
        mid = lambda k, r=r: 0.5 * sum(r[k])  # noqa: E731
        assert c["delta"] == pytest.approx(mid("delta_ratio") * mid("phi"))
        assert c["adhesion"] == pytest.approx(mid("adhesion_ratio") * mid("cohesion"))
        # the k_s band of the class lies in its categories' bands
        lo = min(CATEGORY_KS[k][0] for k in CLASS_CATEGORIES[cls.name])
        hi = max(CATEGORY_KS[k][1] for k in CLASS_CATEGORIES[cls.name])
        assert lo <= r["k_s"][0] <= r["k_s"][1] <= hi, cls.name
    # sands and gravel: delta = r phi stays inside the table's delta range (deg) for every phi
    for name, (d_lo, d_hi) in {"dry_sand": (15, 28), "dense_sand": (20, 30), "sandy_loam": (15, 25), "gravel": (25, 35)}.items():
        r = SOIL_CLASSES[name].ranges
        assert RAD(d_lo) - 1e-12 <= r["delta_ratio"][0] * r["phi"][0] and r["delta_ratio"][1] * r["phi"][1] <= RAD(d_hi) + 1e-12
    with pytest.raises(ValueError, match="missing range 'eps'"):
        SoilClass("x", "x", {k: (0.0, 1.0) for k in SOIL_CLASSES["gravel"].ranges if k != "eps"})


@pytest.mark.parametrize("name", list(SOIL_CLASSES))
def test_preset_resistance_per_cut_area_in_published_band(name):
    """F_r(0) / (b h) at the preset's depth (0.5 m) for each model, against the published k_s band of
    the class's Zelenin categories: Alekseeva and Zelenin inside it, the FEE inside it or up to
    FEE_BELOW_BAND below its lower end."""
    lo = min(CATEGORY_KS[k][0] for k in CLASS_CATEGORIES[name])
    hi = max(CATEGORY_KS[k][1] for k in CLASS_CATEGORIES[name])
    per_area = {}
    for model in SOIL_MODELS:
        soil = soil_preset(name, model)
        assert soil_model_name(soil) == model and float(soil.h) == 0.5
        per_area[model] = float(resistance_magnitude(soil, 0.0, CONTACT)) / float(soil.b * soil.h)
    assert lo <= per_area["alekseeva"] <= hi, per_area
    assert lo <= per_area["zelenin"] <= hi, per_area
    assert lo / FEE_BELOW_BAND <= per_area["fee"] <= hi, per_area


def test_presets_are_float64_numpy_and_paper_preset_exact():
    paper = soil_preset("silty_clay_1996")
    ref = silty_clay_1996()
    for f in dataclasses.fields(ref):
        assert float(getattr(paper, f.name)) == float(getattr(ref, f.name)), f.name
    assert float(soil_preset("silty_clay_1996", h=0.3).h) == 0.3
    for name in SOIL_CLASSES:
        for model, kw in (("alekseeva", {}), ("fee", {}), ("zelenin", {}), ("mixed", {"weights": [1.0, 0.0, 0.0]})):
            leaves = jax.tree_util.tree_leaves(soil_preset(name, model, **kw))
            assert all(isinstance(x, np.ndarray) and x.dtype == np.float64 for x in leaves), (name, model)
    fee = soil_preset("dry_sand", "fee")
    zel = soil_preset("dry_sand", "zelenin")
    assert float(fee.rake) == DEFAULT_RAKE == RAD(60) and float(zel.cutting_angle) == DEFAULT_CUTTING_ANGLE
    c = SOIL_CLASSES["dry_sand"].central()
    assert float(fee.phi) == c["phi"] and float(fee.delta) == c["delta"] and float(zel.blow_count) == c["blow_count"]


def test_make_soil_and_preset_errors():
    props = SOIL_CLASSES["sandy_loam"].central()
    with pytest.raises(ValueError, match="unknown soil model 'mohr'"):
        make_soil("mohr", props)
    with pytest.raises(ValueError, match="'cohesion' is missing"):
        make_soil("fee", {k: v for k, v in props.items() if k != "cohesion"})
    make_soil("zelenin", {"density": 1800.0, "blow_count": 3.0})  # only what the model reads
    with pytest.raises(ValueError, match="unknown soil property 'c_u'"):
        make_soil("alekseeva", {**props, "c_u": 1.0})
    with pytest.raises(ValueError, match="needs weights"):
        make_soil("mixed", props)
    with pytest.raises(ValueError, match="weights are for the mixed model only"):
        make_soil("fee", props, weights=[0, 1, 0])
    with pytest.raises(ValueError, match=r"weights must have shape \(3,\)"):
        make_soil("mixed", props, weights=[0.5, 0.5])
    with pytest.raises(ValueError, match="common shape"):
        make_soil("fee", {**props, "phi": np.full(3, 0.5), "density": np.full(4, 1800.0)})
    with pytest.raises(ValueError, match="rake \\+ delta \\+ phi"):
        make_soil("fee", {**props, "phi": RAD(60), "delta": RAD(60)})
    with pytest.raises(ValueError, match="unknown soil preset 'peat'"):
        soil_preset("peat")
    with pytest.raises(ValueError, match="'silty_clay_1996' with model 'fee'"):
        soil_preset("silty_clay_1996", "fee")
    with pytest.raises(ValueError, match="no option 'rake'"):
        soil_preset("silty_clay_1996", rake=1.0)
    with pytest.raises(TypeError, match="FEESoil"):
        identifiable_products(soil_preset("dry_sand", "fee"))
    with pytest.raises(TypeError, match="not a soil model: dict"):
        soil_model_name({})


# ----------------------------------------------------------------------------- interface: grad, vmap, mixed


# leaves that do not enter the force of a model (density and V_b of Zelenin: payload and fill only)
NO_FORCE_LEAVES = {"fee": (), "zelenin": ("V_b", "density")}


@pytest.mark.parametrize("model", ["fee", "zelenin"])
def test_check_grads_every_leaf(model):
    """check_grads of the tip force w.r.t. all leaves at once, each leaf in relative units
    (leaf = base (1 + u)) so that every leaf weighs in; then leaf by leaf, the reverse-mode
    gradient against central differences."""
    soil = soil_preset("sandy_loam", model, surcharge=2000.0)  # every leaf nonzero
    assert float(tip_force(soil, CONTACT, POS, VEL, CUT)[0]) > 0  # engaged, resisting the motion
    # the bucket nearly full (1.88 of the 1.90 m of cut that fill it), so that V_b acts
    # through the smooth volume cap
    force = jax.jit(lambda s: 1e-4 * tip_force(s, CONTACT, POS, VEL, 1.88))

    def scaled(u):
        return force(jax.tree_util.tree_map(lambda b, x: b * (1.0 + x), soil, u))

    u0 = jax.tree_util.tree_map(np.zeros_like, soil)
    check_grads(scaled, (u0,), order=1, modes=("fwd", "rev"), eps=1e-6)
    jac = jax.jit(jax.jacrev(scaled))(u0)
    h = 1e-6
    for f in dataclasses.fields(soil):
        up = dataclasses.replace(u0, **{f.name: np.float64(h)})
        dn = dataclasses.replace(u0, **{f.name: np.float64(-h)})
        fd = (np.asarray(scaled(up)) - np.asarray(scaled(dn))) / (2 * h)
        ad = np.asarray(getattr(jac, f.name))
        assert np.all(np.isfinite(ad)), f.name
        np.testing.assert_allclose(ad, fd, rtol=1e-6, atol=1e-9, err_msg=f.name)
        if f.name not in NO_FORCE_LEAVES[model]:
            assert np.max(np.abs(ad)) > 1e-6, f.name  # the leaf does act on the force


def test_vmap_over_fee_batch():
    n = 6
    rng = np.random.default_rng(3)
    cls = SOIL_CLASSES["silty_clay"]
    props = {k: rng.uniform(*cls.ranges[k], n) for k in ("density", "phi", "cohesion", "blow_count", "k_s", "eps")}
    props["delta"] = 0.9 * props["phi"]
    props["adhesion"] = 0.5 * props["cohesion"]
    batch = make_soil("fee", props, h=np.linspace(0.3, 0.6, n))
    assert batch.phi.shape == (n,) and batch.rake.shape == (n,)  # every leaf broadcast
    f = jax.jit(jax.vmap(lambda s: tip_force(s, CONTACT, POS, VEL, CUT)))(batch)
    for i in range(n):
        one = jax.tree_util.tree_map(lambda x, i=i: x[i], batch)
        np.testing.assert_allclose(f[i], tip_force(one, CONTACT, POS, VEL, CUT), rtol=1e-13)
    assert len(np.unique(np.round(np.asarray(f[:, 0]), 6))) == n


def test_mixed_soil_one_hot_equals_pure_models_under_vmap():
    props = SOIL_CLASSES["medium_clay"].central()
    pure = [make_soil(m, props) for m in SOIL_MODELS]
    forces = [np.asarray(tip_force(s, CONTACT, POS, VEL, CUT)) for s in pure]
    assert min(np.linalg.norm(forces[i] - forces[j]) for i in range(3) for j in range(i)) > 100.0  # the models differ
    batch = make_soil("mixed", props, weights=np.eye(3))
    assert isinstance(batch, MixedSoil) and batch.fee.b.shape == (3,) and batch.weights.shape == (3, 3)
    f = jax.jit(jax.vmap(lambda s: tip_force(s, CONTACT, POS, VEL, CUT)))(batch)
    for k in range(3):
        np.testing.assert_allclose(f[k], forces[k], rtol=1e-13)
    # a blend is the weighted sum; geometry comes from the Alekseeva member
    w = np.array([0.2, 0.5, 0.3])
    blend = make_soil("mixed", props, weights=w)
    np.testing.assert_allclose(tip_force(blend, CONTACT, POS, VEL, CUT), sum(w[k] * forces[k] for k in range(3)), rtol=1e-13)
    assert soil_model_name(blend) == "mixed" and float(blend.h) == float(blend.alekseeva.h)
    fill = float(soil_lib.bucket_fill(blend, CUT, CONTACT))
    assert fill == pytest.approx(float(soil_lib.bucket_fill(pure[1], CUT, CONTACT)), rel=1e-15) and 0 < fill < 1
    # mixed_soil gives the members one geometry
    other = dataclasses.replace(pure[1], h=np.float64(0.2))
    assert float(mixed_soil(pure[0], other, pure[2], w).fee.h) == float(pure[0].h)


# ----------------------------------------------------------------------------- the simulator


@pytest.fixture(scope="module")
def drag_reference():
    """0.5 s of the default dig's drag (t = 1.8-2.3 s): the edge is 0.5 m deep and cutting."""
    scen = sc.paper_scenario("paper-acceleration")
    sample = jax.jit(lambda m, p: sample_reference(m, p, scen.rate, 2.3, check=False))
    ref = jax.device_get(sample(scen.machine, scen.reference_path()))
    return scen, Reference(*[jnp.asarray(f[1800:2301]) for f in ref])


@pytest.mark.slow
def test_simulator_runs_with_every_model(drag_reference):
    scen, ref = drag_reference
    soils = {
        "fee": soil_preset("sandy_loam", "fee"),
        "zelenin": soil_preset("sandy_loam", "zelenin"),
        "mixed": soil_preset("sandy_loam", "mixed", weights=[0.0, 1.0, 0.0]),
    }
    out = {}
    for name, soil in soils.items():
        s = jax.device_get(simulate(scen.machine, soil, scen.contact, scen.controller, ref, record=False).summary)
        for field in ("mse", "rms", "energy", "fill", "dig_time"):
            assert np.all(np.isfinite(getattr(s, field))), (name, field)
        assert not bool(s.diverged), name
        assert float(s.dig_time) == pytest.approx(0.5, abs=0.002) and 0.2 < float(s.fill) < 0.6, name
        out[name] = s
    # one-hot FEE weights: the mixed soil is the FEE soil; the models give different work
    for a, b in zip(out["mixed"], out["fee"]):
        if a is None:  # a field only a batch of planned paths fills (reference_outside)
            assert b is None
            continue
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12)
    assert abs(float(out["fee"].energy) / float(out["zelenin"].energy) - 1) > 0.05


# ----------------------------------------------------------------------------- TOML


def write(tmp_path, text, name="soil.toml"):
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def _same(a, b):
    assert type(a) is type(b)
    for f in dataclasses.fields(a):
        assert float(getattr(a, f.name)) == float(getattr(b, f.name)), f.name


@pytest.mark.parametrize("model", ["alekseeva", "fee", "zelenin"])
def test_soil_toml_round_trip_each_model(tmp_path, model):
    soil = soil_preset("gravel", model, surcharge=1500.0) if model == "fee" else soil_preset("gravel", model)
    cfg = load_soil(save_soil(tmp_path / "s.toml", soil, SoilContact(ground_height=-1.2, mode="hard")))
    _same(cfg.soil, soil)
    assert cfg.contact["mode"] == "hard" and cfg.contact["ground_height"] == -1.2
    assert soil_to_dict(soil)["soil"]["model"] == model


def test_soil_toml_preset_and_overrides(tmp_path):
    _same(load_soil(write(tmp_path, '[soil]\npreset = "dry_sand"\n')).soil, soil_preset("dry_sand"))
    _same(load_soil(write(tmp_path, '[soil]\npreset = "silty_clay_1996"\n')).soil, silty_clay_1996())
    cfg = load_soil(write(tmp_path, '[soil]\npreset = "stiff_clay"\nmodel = "fee"\nrake = 0.9\nh = 0.3\n[contact]\nsharpness = 80.0\n'))
    _same(cfg.soil, dataclasses.replace(soil_preset("stiff_clay", "fee"), rake=np.float64(0.9), h=np.float64(0.3)))
    assert cfg.contact == {"sharpness": 80.0}
    # optional fields default
    d = soil_to_dict(soil_preset("dry_sand", "zelenin"))
    del d["soil"]["edge_factor"]
    assert float(soil_from_dict(d).soil.edge_factor) == 1.0
    d = soil_to_dict(soil_preset("dry_sand", "fee"))
    del d["soil"]["gravity"]
    assert float(soil_from_dict(d).soil.gravity) == G


def _fee_table():
    return soil_to_dict(soil_preset("sandy_loam", "fee"))


def _zel_table():
    return soil_to_dict(soil_preset("sandy_loam", "zelenin"))


@pytest.mark.parametrize(
    "make, field, words",
    [
        (lambda: {"soil": {**_fee_table()["soil"], "model": "mixed"}}, "soil.model", "unknown model 'mixed'"),
        (lambda: {"soil": {k: v for k, v in _fee_table()["soil"].items() if k != "model"}}, "soil.model", "missing key"),
        (lambda: {"soil": {k: v for k, v in _fee_table()["soil"].items() if k != "cohesion"}}, "soil.cohesion", "missing key"),
        (lambda: {"soil": {**_fee_table()["soil"], "k_s": 1.0}}, "soil.k_s", "unknown key"),
        (lambda: {"soil": {**_fee_table()["soil"], "b": -0.61}}, "soil.b", "positive"),
        (lambda: {"soil": {**_fee_table()["soil"], "phi": 1.6}}, "soil.phi", "[0, pi/2)"),
        (lambda: {"soil": {**_fee_table()["soil"], "delta": -0.1}}, "soil.delta", "[0, pi/2)"),
        (lambda: {"soil": {**_fee_table()["soil"], "rake": 3.2}}, "soil.rake", "(0, pi)"),
        (lambda: {"soil": {**_fee_table()["soil"], "rake": 2.5}}, "soil.rake", "failure wedge"),
        (lambda: {"soil": {**_fee_table()["soil"], "adhesion": -5.0}}, "soil.adhesion", "non-negative"),
        (lambda: {"soil": {**_fee_table()["soil"], "gravity": 0.0}}, "soil.gravity", "positive"),
        (lambda: {"soil": {**_fee_table()["soil"], "surcharge": "heavy"}}, "soil.surcharge", "not a number"),
        (lambda: {"soil": {**_zel_table()["soil"], "cutting_angle": 45.0}}, "soil.cutting_angle", "(0, pi/2]"),
        (lambda: {"soil": {**_zel_table()["soil"], "blow_count": 0.0}}, "soil.blow_count", "positive"),
        (lambda: {"soil": {**_zel_table()["soil"], "direction_offset": 1.6}}, "soil.direction_offset", "pi/2"),
        (lambda: {"soil": {**_zel_table()["soil"], "phi": 0.5}}, "soil.phi", "unknown key"),
        (lambda: {"soil": {"preset": "peat"}}, "soil.preset", "unknown preset 'peat'"),
        (lambda: {"soil": {"preset": 3}}, "soil.preset", "unknown preset 3"),
        (lambda: {"soil": {"preset": "silty_clay_1996", "model": "fee"}}, "soil.model", "only as an 'alekseeva' soil"),
        (lambda: {"soil": {"preset": "dry_sand", "model": "fee", "k_s": 1e4}}, "soil.k_s", "unknown key"),
        (lambda: {"soil": {"preset": "dry_sand", "model": "fee", "phi": 2.0}}, "soil.phi", "[0, pi/2)"),
        (lambda: {"soil": {"preset": "dry_sand", "model": "zelenin", "edge_factor": -1.0}}, "soil.edge_factor", "positive"),
    ],
)
def test_soil_toml_errors(tmp_path, make, field, words):
    import tomli_w

    p = write(tmp_path, tomli_w.dumps(make()), "bad.toml")
    with pytest.raises(ConfigError) as exc:
        load_soil(p)
    msg = str(exc.value)
    assert str(p) in msg and f"{field}:" in msg and words in msg, msg


def test_mixed_soil_has_no_file_form(tmp_path):
    with pytest.raises(ConfigError, match="no file form for MixedSoil"):
        save_soil(tmp_path / "m.toml", soil_preset("dry_sand", "mixed", weights=[1.0, 0.0, 0.0]))
    assert list(tmp_path.iterdir()) == []
    assert isinstance(load_soil(save_soil(tmp_path / "a.toml", silty_clay_1996())).soil, AlekseevaSoil)


@pytest.mark.parametrize("model", ["alekseeva", "fee", "zelenin", "mixed"])
def test_float32_soils_stay_float32(model):
    from exdyn_jax.soil import SoilContact, tip_force
    from exdyn_jax.soil_classes import SOIL_CLASSES, make_soil

    props = {k: np.float32(v) for k, v in SOIL_CLASSES["sandy_loam"].central().items()}
    kw = {"weights": np.asarray([0.2, 0.5, 0.3], np.float32)} if model == "mixed" else {}
    soil = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float32), make_soil(model, props, **kw))
    contact = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float32), SoilContact())
    f = jax.jit(tip_force)(soil, contact, np.asarray([6.0, -1.7], np.float32), np.asarray([-0.5, 0.0], np.float32),
                           np.float32(0.8))
    assert f.dtype == np.float32
