"""Values in error messages.

A NumPy scalar's ``repr`` is ``np.float64(1.0)`` and an array's
``array([...])``: in a message a user reads they should look like the numbers
they wrote. Kept free of JAX imports (it is used by the checks that run before
anything compiles).
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["shown"]


def shown(value: Any) -> str:
    """``repr(value)`` with NumPy scalars as Python numbers and NumPy (or JAX)
    arrays as nested lists: ``shown(np.float64(1.0)) == '1.0'``."""
    if isinstance(value, np.generic):
        return repr(value.item())
    if isinstance(value, np.ndarray) or (hasattr(value, "__array__") and hasattr(value, "shape") and hasattr(value, "dtype")):
        return repr(np.asarray(value).tolist())
    if isinstance(value, (list, tuple)):
        inner = ", ".join(shown(v) for v in value)
        return f"[{inner}]" if isinstance(value, list) else f"({inner}{',' if len(value) == 1 else ''})"
    return repr(value)
