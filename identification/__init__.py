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

Not built yet: the simulation-error fit, experiment design, the benchmark and
``exdyn identify`` (see the project's issue).
"""
