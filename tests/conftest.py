import jax
import pytest

# Tests run in float64: enabled here explicitly, never as an import side effect.
jax.config.update("jax_enable_x64", True)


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
