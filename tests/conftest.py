import jax
import pytest

# Tests run in float64: enabled here explicitly, never as an import side effect.
jax.config.update("jax_enable_x64", True)


@pytest.fixture(scope="session")
def machine():
    from exdyn_jax import koivo1996

    return koivo1996()
