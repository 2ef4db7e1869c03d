"""The ``exdyn`` command line (``exdyn dig|tune|montecarlo|identify|excite|import``).

:mod:`~exdyn_jax.cli.main` holds the top-level parser and the choice of verb,
one module per verb runs it, and :mod:`~exdyn_jax.cli.common` holds what the
verbs share. ``python -m exdyn_jax.cli`` runs the command as the console
script ``exdyn`` does.
"""

from exdyn_jax.cli.main import build_parser, main

__all__ = ["build_parser", "main"]
