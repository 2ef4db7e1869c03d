"""System identification from recorded digs.

* :mod:`identification.data`: loading and checking logs in the recorded-dig
  format, strokes to angles, pressures to forces, resampling, smoothed
  derivatives, engagement and cut length, windows.
* :mod:`identification.regressor`: the dynamic regressor (inertial, friction
  and soil parameters) by autodiff, and the identifiable base parameters.
* :mod:`identification.least_squares`: the linear least-squares baseline with
  standard errors, correlations and identifiability statements.
* :mod:`identification.equation_error`: the physically consistent fit of the
  physical parameters (log-parametrised, optional priors) by optax on the
  equation error, with Gauss-Newton standard errors.

* :mod:`identification.simulation_error`: the simulation-error fit by
  multiple shooting through the open-loop rollout, with sensor terms.
* :mod:`identification.drive`: the hydraulic drive's constants (bulk
  modulus, valve rated flows, leakages, spool time constants, command delay)
  from logged pressures and spool commands, by the equation error of the
  pressure equations' integral form (``exdyn identify --fit hydraulic``).
* :mod:`identification.design`: an exciting trajectory minimising the
  condition number of the regressor within the machine's limits.
* :mod:`identification.holdout`: many logs as one data set, held-out split,
  prediction error.
* :mod:`identification.options`: the fits' options as small frozen objects
  (:class:`Prior`, :class:`Shooting`, :class:`Solver`, :class:`Selection`,
  :class:`Equations`), exported here.
* :mod:`identification.identify`: the pipeline from logs to a fitted machine
  and report (behind ``exdyn identify``; :mod:`exdyn_jax.cli.identify`).
* :mod:`identification.examples`: synthetic logs with a known truth, and the
  example shipped with the package.
* :mod:`identification.log_import`: logs from real machines (MCAP, ROS bags,
  HDF5, CSV) into recorded digs (behind ``exdyn import`` and
  ``exdyn identify --map``).
"""

from identification.options import Equations, Prior, Selection, Shooting, Solver

__all__ = ["Equations", "Prior", "Selection", "Shooting", "Solver"]
