import jax
import pytest

# float64 and strict dtype promotion for the tests only; the library never sets them.
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")


@pytest.fixture(scope="session")
def paper():
    import cfc_jax

    return cfc_jax.paper_params()
