"""``python -m exdyn_jax.cli``: the ``exdyn`` command."""

import sys

from exdyn_jax.cli import main

__all__: list[str] = []

if __name__ == "__main__":
    sys.exit(main())
