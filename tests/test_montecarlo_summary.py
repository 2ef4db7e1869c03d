"""Summary statistics, sensitivities and figures of a Monte-Carlo results table."""

import json
import math
import warnings

import numpy as np
import pytest

from montecarlo.spec import default_spec_path, draw_samples, load_spec
from montecarlo.summary import (
    FLAGS,
    KEY_OUTPUTS,
    OUTPUTS,
    plot_summary,
    rank_correlations,
    summarize,
)

SAMPLED = ("cohesion", "phi", "cut_depth", "kf")
PNG = b"\x89PNG\r\n\x1a\n"


def no_failures(t, n):
    """The failure columns of ``n`` digs none of which failed."""
    t["divergence_time"] = np.full(n, np.inf)
    t["stall_time"] = np.full(n, np.inf)
    t["stall_joint"] = np.full(n, -1, np.int32)
    for f in FLAGS:
        t[f] = np.zeros(n, bool)


def synthetic(n=3000, seed=0, fail_every=0):
    """A results table where ``mse`` rises monotonically (not linearly) with
    ``cohesion`` and nothing else; ``fill`` falls with ``cut_depth``; ``kf`` is
    constant; every other output is noise independent of the parameters."""
    rng = np.random.default_rng(seed)
    t = {
        "sample": np.arange(n),
        "soil_class": rng.choice(["dry_sand", "silty_clay", "stiff_clay"], n),
        "model": rng.choice(["alekseeva", "fee"], n),
        "cohesion": rng.uniform(0, 1e5, n),
        "phi": rng.uniform(0.1, 0.6, n),
        "cut_depth": rng.uniform(0.3, 0.6, n),
        "kf": np.full(n, 0.2),
    }
    for o in OUTPUTS:
        t[o] = rng.lognormal(0.0, 1.0, n)
    t["mse"] = 1e-4 * np.exp(t["cohesion"] / 2e4)
    t["rms"] = np.sqrt(t["mse"])
    t["fill"] = 1.0 - (t["cut_depth"] - 0.3) ** 3
    for r in ("boom", "arm", "bucket"):
        t[f"peak_ratio_{r}"] = rng.uniform(0.5, 1.0, n)
    t["peak_ratio_boom"][: n // 10] = 1.0  # at the limit
    no_failures(t, n)
    if fail_every:
        rows = np.arange(n) % fail_every == 0
        t["diverged"][rows] = True
        t["failed"][rows] = True
        t["divergence_time"][rows] = rng.uniform(0.5, 4.0, rows.sum())
        t["mse"][rows] = 1e9  # garbage that must not reach the statistics
        t["unreachable"][1] = t["failed"][1] = True
        stalls = np.arange(n) % fail_every == 3  # the machine could not do these: counted apart
        t["stalled"][stalls] = t["failed"][stalls] = True
        t["stall_time"][stalls] = rng.uniform(1.0, 3.0, stalls.sum())
        t["stall_joint"][stalls] = np.arange(stalls.sum()) % 3
        t["mse"][stalls] = 1e8
    t["saturated"] = t["peak_ratio_boom"] >= 1.0
    return t


def test_sensitivity_ranks_the_driving_parameter_first():
    t = synthetic()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a constant column must not warn
        s = summarize(t, sampled=SAMPLED)
    sens = s["sensitivity"]
    assert sens["method"] == "spearman" and sens["outputs"] == list(KEY_OUTPUTS)
    assert sens["ranking"]["mse"][0] == "cohesion"
    assert sens["rho"]["cohesion"]["mse"] == pytest.approx(1.0, abs=1e-12)
    assert abs(sens["rho"]["phi"]["mse"]) < 0.08 and abs(sens["rho"]["cut_depth"]["mse"]) < 0.08
    assert sens["ranking"]["fill"][0] == "cut_depth"
    assert sens["rho"]["cut_depth"]["fill"] == pytest.approx(-1.0, abs=1e-12)
    assert sens["rho"]["kf"]["mse"] is None and sens["p_value"]["kf"]["mse"] is None
    assert sens["ranking"]["mse"][-1] == "kf"  # undefined last
    assert sens["rho"]["cohesion"]["failed"] is None  # nothing failed: constant output
    assert sens["count"]["mse"] == len(t["sample"])


def test_failed_samples_are_counted_and_excluded():
    t = synthetic(fail_every=7)
    s = summarize(t, sampled=SAMPLED)
    failed = t["failed"]
    ok = ~failed
    assert s["n"] == len(failed) and s["n_ok"] == int(ok.sum())
    f = s["failures"]
    assert f["failed"] == int(failed.sum()) and f["diverged"] == int(t["diverged"].sum()) and f["unreachable"] == 1
    assert f["stalled"] == int(t["stalled"].sum()) > 0 and not np.any(t["stalled"] & t["diverged"])
    assert f["failed"] == f["diverged"] + f["stalled"] + 1  # the unreachable one: row 1
    assert f["saturated"] == int(t["saturated"].sum())
    for c, counts in f["by_class"].items():
        rows = t["soil_class"] == c
        assert counts == {"n": int(rows.sum()), **{k: int((t[k] & rows).sum()) for k in FLAGS}}
    assert sum(v["n"] for v in f["by_model"].values()) == s["n"]
    assert f["divergence_time"]["count"] == int(t["diverged"].sum())
    stalls = t["stall_time"][t["stalled"]]
    assert f["stall_time"]["count"] == stalls.size and f["stall_time"]["min"] == stalls.min()
    assert f["stall_joint"] == {j: int(np.sum(t["stall_joint"] == i)) for i, j in enumerate(("boom", "arm", "bucket"))}
    assert sum(f["stall_joint"].values()) == f["stalled"]
    assert s["outputs"]["mse"]["all"]["max"] < 1.0  # the garbage of failed rows is not there
    assert s["outputs"]["mse"]["all"]["count"] == int(ok.sum())
    # failures driven by nothing sampled: a weak correlation, but defined
    assert s["sensitivity"]["rho"]["cohesion"]["failed"] is not None


def test_statistics_equal_numpy():
    t = synthetic(fail_every=5)
    s = summarize(t, sampled=SAMPLED)
    ok = ~t["failed"]
    for o in ("mse", "energy", "peak_force_arm"):
        for group, rows in [("all", ok)] + [(c, ok & (t["soil_class"] == c)) for c in ("dry_sand", "stiff_clay")]:
            st = s["outputs"][o]["all"] if group == "all" else s["outputs"][o]["by_class"][group]
            x = t[o][rows]
            p5, p50, p95 = np.percentile(x, [5, 50, 95])
            assert st["count"] == x.size
            np.testing.assert_allclose([st["mean"], st["std"], st["min"], st["p5"], st["p50"], st["p95"], st["max"]],
                                       [x.mean(), x.std(ddof=1), x.min(), p5, p50, p95, x.max()], rtol=1e-13)
    rows = ok & (t["model"] == "fee")
    assert s["outputs"]["fill"]["by_model"]["fee"]["p50"] == pytest.approx(np.median(t["fill"][rows]), rel=1e-13)
    assert s["outputs"]["mse"]["unit"] == "rad^2" and s["outputs"]["peak_force_boom"]["unit"] == "N"
    assert s["parameters"]["phi"]["count"] == s["n"]  # inputs over every sample


def test_summary_is_strict_json_with_nulls_for_non_finite():
    t = synthetic(n=400, fail_every=3)
    t["failed"][t["soil_class"] == "dry_sand"] = True  # a class with no successful dig
    i, j = np.flatnonzero(~t["failed"])[:2]
    t["energy"][i] = np.nan  # non-finite outputs of successful digs
    t["energy"][j] = np.inf
    s = summarize(t, sampled=SAMPLED, limits={"boom": (2.0e5, 1.5e5), "arm": (1e5, 8e4)})
    text = json.dumps(s, allow_nan=False)
    assert json.loads(text) == s
    e = s["outputs"]["energy"]["all"]
    assert e["non_finite"] == 2 and e["count"] == int((~t["failed"]).sum()) - 2
    assert math.isfinite(e["mean"])
    empty = s["outputs"]["mse"]["by_class"]["dry_sand"]
    assert empty["count"] == 0 and empty["mean"] is None and empty["p95"] is None
    assert s["rams"]["boom"]["limit_push"] == 2.0e5 and s["rams"]["bucket"]["limit_push"] is None
    ok = ~t["failed"]
    assert s["rams"]["boom"]["at_limit"] == int((t["peak_ratio_boom"][ok] >= 1.0).sum())
    assert s["classes"] == ["dry_sand", "silty_clay", "stiff_clay"]


@pytest.mark.parametrize("change, match", [
    (lambda t: t.pop("mse"), "missing column.*'mse'"),
    (lambda t: t.update(fill=t["fill"][:-1]), "'fill': has"),
    (lambda t: t["diverged"].__setitem__(3, True), "'failed': sample 3"),
    (lambda t: (t["stalled"].__setitem__(4, True), t["stall_joint"].__setitem__(4, 1)), "'failed': sample 4"),
    (lambda t: t["stall_joint"].__setitem__(5, 2), "'stall_joint': sample 5"),
    (lambda t: t["stall_joint"].__setitem__(6, 3), "'stall_joint': must hold joint indices"),
    (lambda t: t.pop("stall_time"), "missing column.*'stall_time'"),
    (lambda t: t.update(energy=t["energy"].astype(str)), "'energy': must be numeric"),
    (lambda t: t.update(saturated=np.full(len(t["sample"]), 2)), "'saturated': a flag"),
])
def test_bad_tables_name_the_column(change, match):
    t = synthetic(n=50)
    change(t)
    with pytest.raises(ValueError, match=match):
        summarize(t, sampled=SAMPLED)


def test_bad_sampled_and_limits():
    t = synthetic(n=50)
    with pytest.raises(ValueError, match="missing column.*'delta'"):
        summarize(t, sampled=("delta",))
    with pytest.raises(ValueError, match="sampled: 'mse' is a result column"):
        summarize(t, sampled=("mse",))
    with pytest.raises(ValueError, match=r"limits\['stick'\]: unknown ram"):
        summarize(t, sampled=SAMPLED, limits={"stick": (1.0, 1.0)})
    with pytest.raises(ValueError, match=r"limits\['arm'\]: the force limits must be positive"):
        summarize(t, sampled=SAMPLED, limits={"arm": (1.0, -1.0)})


def test_flags_read_back_from_csv_as_strings():
    t = synthetic(n=200, fail_every=4)
    s1 = summarize(t, sampled=SAMPLED)
    for f in FLAGS:
        t[f] = np.where(t[f], "True", "False")
    assert summarize(t, sampled=SAMPLED) == s1


def test_rank_correlations_alone_match_the_summary():
    t = synthetic(n=500, fail_every=9)
    assert rank_correlations(t, sampled=SAMPLED) == json.loads(json.dumps(summarize(t, sampled=SAMPLED)["sensitivity"]))


@pytest.mark.slow
def test_figures_are_written(tmp_path):
    t = synthetic(n=600, fail_every=11)
    paths = plot_summary(t, tmp_path / "figs", sampled=SAMPLED)
    names = {p.name for p in paths}
    assert names == {"outputs_by_class.png", "outputs_by_model.png", "ram_peaks.png", "sensitivity.png", "flags_by_class.png"}
    for p in paths:
        data = p.read_bytes()
        assert data.startswith(PNG) and len(data) > 20_000, p.name
    assert sorted(x.name for x in (tmp_path / "figs").iterdir()) == sorted(names)  # no temporary files left


@pytest.mark.slow
def test_figures_when_every_dig_failed(tmp_path):
    t = synthetic(n=60)
    t["failed"][:] = t["diverged"][:] = True
    s = summarize(t, sampled=SAMPLED)
    assert s["n_ok"] == 0 and s["outputs"]["rms"]["all"]["mean"] is None
    assert all(r is None for r in s["sensitivity"]["rho"]["phi"].values())  # nothing left to correlate
    paths = plot_summary(t, tmp_path, sampled=SAMPLED)
    assert all(p.read_bytes().startswith(PNG) for p in paths)


@pytest.mark.slow
def test_summary_of_a_table_built_from_drawn_samples(tmp_path):
    spec = load_spec(default_spec_path())
    smp = draw_samples(spec, 800, 3)
    t = dict(smp.columns())
    n = len(smp)
    rng = np.random.default_rng(1)
    for o in OUTPUTS:
        t[o] = rng.uniform(0.0, 1.0, n)
    t["energy"] = 1e3 * t["cohesion"] / 1e4 + rng.uniform(0, 1, n)  # driven by cohesion
    no_failures(t, n)
    s = summarize(t, sampled=spec.sampled_names())
    assert s["n"] == 800 and set(s["classes"]) == set(np.unique(smp.soil_class))
    assert s["sensitivity"]["ranking"]["energy"][0] == "cohesion"
    assert len(plot_summary(t, tmp_path, sampled=spec.sampled_names())) == 5
