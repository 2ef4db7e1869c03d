"""The XLA:CPU settings the CLI starts with: what they add, when they apply,
and that the simulator's results do not depend on them."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest
from conftest import TEST_XLA_FLAGS

from exdyn_jax.xla_options import FAST_COMPILE_FLAGS, fast_compile_xla_flags, use_fast_compile


def test_flags_are_added_once_and_never_override_the_user():
    assert fast_compile_xla_flags("") == " ".join(FAST_COMPILE_FLAGS)
    user = "--xla_force_host_platform_device_count=2"
    assert fast_compile_xla_flags(user) == f"{user} {' '.join(FAST_COMPILE_FLAGS)}"
    once = fast_compile_xla_flags(user)
    assert fast_compile_xla_flags(once) == once
    mine = "--xla_cpu_use_fusion_emitters=true"
    assert fast_compile_xla_flags(mine) == mine
    # other flags by the same rule (the tests add theirs so)
    assert fast_compile_xla_flags(user, TEST_XLA_FLAGS) == f"{user} {' '.join(TEST_XLA_FLAGS)}"
    assert fast_compile_xla_flags(" ".join(TEST_XLA_FLAGS), TEST_XLA_FLAGS) == " ".join(TEST_XLA_FLAGS)


_PROBE = r"""
import json, os
from exdyn_jax.xla_options import use_fast_compile
import jax
import numpy as np
applied = use_fast_compile()
jax.config.update("jax_enable_x64", True)
from exdyn_jax.reference import Reference
from exdyn_jax.scenario import paper_scenario, plan_reference
from exdyn_jax.simulation import simulate
s = paper_scenario("paper-acceleration")
ref = Reference(*(a[:1500] for a in plan_reference(s)))  # 1.5 s: into the soil
res = simulate(s.machine, s.soil, s.contact, s.controller, ref)
print(json.dumps({"applied": applied, "flags": os.environ.get("XLA_FLAGS", ""),
                  "q": [float.hex(float(v)) for v in res.q[-1]] + [float.hex(float(res.ram_force[-1, 0]))]}))
"""


def _probe(**env) -> dict:
    full = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "EXDYN_FAST_COMPILE")}
    full.update(env)
    out = subprocess.run([sys.executable, "-c", _PROBE], env=full, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_applies_before_the_backend_starts_and_keeps_results_to_rounding():
    fast = _probe()
    assert fast["applied"] and fast["flags"] == " ".join(FAST_COMPILE_FLAGS)
    off = _probe(EXDYN_FAST_COMPILE="off")
    assert not off["applied"] and off["flags"] == ""
    tests = _probe(XLA_FLAGS=" ".join(TEST_XLA_FLAGS))  # the test suite's setting (conftest)
    assert tests["applied"] and tests["flags"] == " ".join(TEST_XLA_FLAGS + FAST_COMPILE_FLAGS)
    # the same dig with either emitter, and without LLVM's costly passes: bit for bit on
    # most machines, but on one AMD EPYC the boom ram's force came out one unit in the
    # last place apart, so rounding is what the test allows (docs/benchmarks.md,
    # "XLA:CPU options")
    values = [np.array([float.fromhex(v) for v in probe["q"]]) for probe in (fast, off, tests)]
    np.testing.assert_allclose(values[1], values[0], rtol=1e-14, atol=0)
    np.testing.assert_allclose(values[2], values[0], rtol=1e-14, atol=0)


def test_too_late_once_the_backend_has_started(monkeypatch):
    """In this process (the tests') the backend runs already: the flags cannot
    apply any more, and nothing changes."""
    monkeypatch.delenv("EXDYN_FAST_COMPILE", raising=False)  # not turned off: too late is the reason
    jax.numpy.zeros(1).block_until_ready()
    before = os.environ.get("XLA_FLAGS")
    assert use_fast_compile() is False
    assert os.environ.get("XLA_FLAGS") == before
