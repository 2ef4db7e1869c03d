"""Values in error messages read as the numbers a user wrote, not NumPy reprs."""

import numpy as np
import pytest

from exdyn_jax.messages import shown


def test_shown_writes_numpy_values_as_python_ones():
    assert shown(np.float64(1.0)) == "1.0" and shown(np.int32(3)) == "3"
    assert shown(np.array([1.0, 2.5])) == "[1.0, 2.5]"
    assert shown([np.float64(0.1), 2]) == "[0.1, 2]" and shown((np.float32(0.5),)) == "(0.5,)"
    assert shown("abc") == "'abc'" and shown(None) == "None"


def test_a_library_check_names_a_numpy_value_plainly():
    from exdyn_jax.machine import koivo1996
    from identification.design import design_excitation

    with pytest.raises(ValueError) as exc:
        design_excitation(koivo1996(), margin=np.float64(0.5))
    assert str(exc.value) == "margin: must be a fraction in [0, 0.5), got 0.5"
    with pytest.raises(ValueError, match=r"got \[1.0, -1.0, 1.0\]$"):
        design_excitation(koivo1996(), speed_limit=np.array([1.0, -1.0, 1.0]))
