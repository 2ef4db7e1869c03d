import os
from pathlib import Path

import jax
import pytest

from exdyn_jax.xla_options import fast_compile_xla_flags, use_fast_compile

# Tests run in float64: enabled here explicitly, never as an import side effect.
jax.config.update("jax_enable_x64", True)
#: XLA:CPU flags of the tests alone, on top of the CLI's: skip LLVM's costly
#: optimisation passes. Compilation is most of the suite's time on a clean
#: clone, and the tests run each program only a few times, so compiling
#: faster and running a little slower is the better trade here, with the same
#: results to the bit (test_xla_options checks the dig; the gradient's check is
#: benchmarks/bench_test_flags.py; figures in docs/benchmarks.md, "XLA:CPU
#: options"). Not for the product: there the run time counts.
TEST_XLA_FLAGS = ("--xla_llvm_disable_expensive_passes=true",)


# The XLA:CPU settings the CLI uses (faster compiles, same results) and the
# tests' own; set before the backend starts, and inherited by the notebooks'
# kernels and subprocesses.
os.environ["XLA_FLAGS"] = fast_compile_xla_flags(os.environ.get("XLA_FLAGS", ""), TEST_XLA_FLAGS)
use_fast_compile()

# One on-disk compilation cache for the whole session: the two xdist workers,
# the notebooks' kernels and the CLI's subprocesses compile the same
# simulators, and each loads what another has already compiled. It lives in
# the checkout (a clean clone starts cold), never in the user's home; the
# environment variables carry it into subprocesses.
_CACHE = Path(__file__).resolve().parents[1] / ".jax-cache-tests"
os.environ["JAX_COMPILATION_CACHE_DIR"] = str(_CACHE)
os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0.5"
jax.config.update("jax_compilation_cache_dir", str(_CACHE))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


@pytest.fixture(scope="session")
def machine():
    from exdyn_jax import koivo1996

    return koivo1996()


# --- identification: the nominal machine and one perturbed from it (every
# inertial and friction constant scaled by its own factor), shared by its tests


@pytest.fixture(scope="module")
def nominal():
    from exdyn_jax import koivo1996

    return koivo1996()


@pytest.fixture(scope="module")
def true_machine(nominal):
    from test_identification_ls import perturbed

    return perturbed(nominal)


# --- the order of the modules

#: The modules that take longest on a clean clone (cold compilation cache, two
#: workers; docs/benchmarks.md, "The test suite"), longest first. With
#: ``-n 2 --dist loadscope`` a module runs whole on one worker, in the order
#: collected; in file-name order ``test_simulation.py``, its batch sibling and
#: ``test_tuning.py`` came last. On CI's clean clone the order gains little,
#: less than the machine's run-to-run spread: it guards against a long module
#: starting when the other worker is nearly done, which would leave one core
#: idle for the whole of that module.
LONGEST_FIRST = (
    "test_simulation.py", "test_montecarlo_run.py", "test_tuning.py", "test_identify_cli.py",
    "test_identification_simulation.py", "test_notebooks.py", "test_identification_momentum.py",
    "test_simulation_batch.py",
)


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: the rest keep their order
